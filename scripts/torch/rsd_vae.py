"""The conditional VAE of daemon/vae/vae.h in PyTorch: the reference for the C implementation
(scripts/make-vae-fixtures, tests/unit/test_vae_torch.c), the peer of its benchmark
(scripts/torch/bench_vae.py) and the loader of the daemon's exports.

The module mirrors vae.h exactly: the same state_dict names and shapes (the C side names its
tensors after this module), the same loss, Adam and BatchNorm semantics. Config: a dict with
the keys of rsd_vae_config (the JSON of rsd_vae_config_to_json), see default_config().

Both variants of vae.h: "thesis" (the default when the config has no "variant": outputs
[residual, dropout] through tanh, the MSE loss) and "calibrated" (res.1 with 2 output channels
and drop.1, neither with an activation: outputs [μ, t, ℓ], the Bernoulli × Gaussian NLL with
free bits; ln σ = ln sigma0 + clamp(t, −10, 10)). sample_noise() draws a frame of noise from
either's output at the network's resolution.

Safetensors are read and written here in pure Python (Debian 12 has no python3-safetensors):
8-byte little-endian header length N, N bytes of JSON {name: {dtype, shape, data_offsets}},
"__metadata__" {str: str}, then the data.

Command line (for tests and by hand):
  rsd_vae.py check-export FILE [REFERENCE.safetensors PREFIX [BATCHES]]
      load_state_dict(strict=True) of a C export; with a reference, compares each state_dict
      float tensor with REFERENCE's "<PREFIX><name>" (fails above 1e-4) and each BN's
      num_batches_tracked with BATCHES.
"""
import json
import math
import struct
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

LEVELS = 5
FORMAT = "rsd-vae/1"


VARIANTS = ("thesis", "calibrated")
T_CLAMP = 10.0          # |t| bound of the calibrated variant's log-σ offset
KL_ACTIVE = 0.01        # nats: a latent dimension with batch KL at least this is "active"


def default_config(size=256, variant=None):
    """rsd_vae_config_default. variant None: the thesis config without the keys "variant",
    "free_bits", "sigma0" (what the files from before the calibrated variant hold, and what the
    thesis fixtures' metadata is); "thesis" or "calibrated": with them, first (the order of
    rsd_vae_config)."""
    c = {}
    if variant is not None:
        c.update({"variant": variant, "free_bits": 0.05, "sigma0": 1e-3})
    c.update({
        "size": size, "kernel": 8, "z_dim": 100,
        "enc": [32, 64, 128, 256, 256], "up": [256, 128, 64], "head": 32,
        "lambda": 100.0, "beta": 1.0,
        "lr": 2e-4, "beta1": 0.5, "beta2": 0.999, "adam_eps": 1e-8,
        "bn_momentum": 0.1, "bn_eps": 1e-5, "leak": 0.2,
    })
    return c


def config_from_json(text_or_dict):
    """Missing keys default, unknown keys ignored (as rsd_vae_config_from_json). The keys of the
    calibrated variant ("variant", "free_bits", "sigma0") are in the result when the input has
    any of them; a config without them is a thesis model's and stays as it was."""
    d = json.loads(text_or_dict) if isinstance(text_or_dict, str) else dict(text_or_dict)
    has_variant_keys = any(k in d for k in ("variant", "free_bits", "sigma0"))
    c = default_config(int(d.get("size", 256)), d.get("variant", "thesis") if has_variant_keys else None)
    for k in c:
        if k in d:
            c[k] = d[k]
    c["enc"] = [int(x) for x in c["enc"]]
    c["up"] = [int(x) for x in c["up"]]
    if has_variant_keys:
        c["free_bits"] = float(c["free_bits"])
        c["sigma0"] = float(c["sigma0"])
    return c


def variant(c):
    """The config's variant: "thesis" when it has no "variant"."""
    return c.get("variant", "thesis")


def out_channels(c):
    """rsd_vae_out_channels: 2 (thesis: residual, dropout) or 3 (calibrated: μ, t, ℓ)."""
    return 3 if variant(c) == "calibrated" else 2


def config_check(c):
    s, k = c["size"], c["kernel"]
    if s < 32 or s % 32:
        raise ValueError("size %d is not a positive multiple of 32" % s)
    if k < 2 or k % 2:
        raise ValueError("kernel %d is not even and >= 2" % k)
    if len(c["enc"]) != LEVELS or len(c["up"]) != 3:
        raise ValueError("enc needs %d widths and up 3" % LEVELS)
    if variant(c) not in VARIANTS:
        raise ValueError("variant %r is neither thesis nor calibrated" % (c["variant"],))
    if "variant" in c and not (c["sigma0"] > 0 and c["free_bits"] >= 0):
        raise ValueError("sigma0 %g must be > 0 and free_bits %g >= 0" % (c["sigma0"], c["free_bits"]))


class Block(nn.Module):
    """conv (or convT) [→ BN]; the activation is applied by the caller."""

    def __init__(self, conv, bn=None):
        super().__init__()
        self.conv = conv
        if bn is not None:
            self.bn = bn


class RsdVae(nn.Module):
    def __init__(self, config):
        super().__init__()
        c = config_from_json(config)
        config_check(c)
        self.config = c
        self.calibrated = variant(c) == "calibrated"
        s, k, zd = c["size"], c["kernel"], c["z_dim"]
        b, p = s // 32, k // 2 - 1
        enc, up, head = c["enc"], c["up"], c["head"]

        def bn(ch):
            return nn.BatchNorm2d(ch, eps=c["bn_eps"], momentum=c["bn_momentum"])

        def down(cin, cout):
            return Block(nn.Conv2d(cin, cout, k, stride=2, padding=p, bias=False), bn(cout))

        def upb(cin, cout, with_bn=True):
            return Block(nn.ConvTranspose2d(cin, cout, k, stride=2, padding=p, bias=not with_bn),
                         bn(cout) if with_bn else None)

        self.enc = nn.ModuleList([down(2 if i == 0 else enc[i - 1], enc[i]) for i in range(LEVELS)])
        self.enc_mu = nn.Conv2d(enc[4], zd, b, stride=1, padding=0, bias=True)
        self.enc_logvar = nn.Conv2d(enc[4], zd, b, stride=1, padding=0, bias=True)
        self.zup = Block(nn.ConvTranspose2d(zd, enc[4], b, stride=1, padding=0, bias=False), bn(enc[4]))
        self.cond = nn.ModuleList([down(4 if i == 0 else enc[i - 1], enc[i]) for i in range(LEVELS)])
        self.up = nn.ModuleList([upb(2 * enc[4] if i == 0 else up[i - 1], up[i]) for i in range(3)])
        self.res = nn.ModuleList([upb(up[2], head), upb(head, 2 if self.calibrated else 1, with_bn=False)])
        self.drop = nn.ModuleList([upb(up[2], head), upb(head, 1, with_bn=False)])

    def init_dcgan(self, generator=None):
        """conv/convT weights N(0, 0.02), BN weight N(1, 0.02), BN bias and conv biases 0."""
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                    m.weight.normal_(0.0, 0.02, generator=generator)
                    if m.bias is not None:
                        m.bias.zero_()
                elif isinstance(m, nn.BatchNorm2d):
                    m.weight.normal_(1.0, 0.02, generator=generator)
                    m.bias.zero_()
        return self

    def _act(self, blk, x):
        return F.leaky_relu(blk.bn(blk.conv(x)), self.config["leak"])

    def encode(self, target):
        h = target
        for blk in self.enc:
            h = self._act(blk, h)
        return self.enc_mu(h).flatten(1), self.enc_logvar(h).flatten(1)

    def decode(self, cond, z):
        n = z.shape[0]
        hz = self._act(self.zup, z.reshape(n, -1, 1, 1))
        hc = cond
        for blk in self.cond:
            hc = self._act(blk, hc)
        h = torch.cat([hz, hc], 1)
        for blk in self.up:
            h = self._act(blk, h)
        r = self.res[1].conv(self._act(self.res[0], h))
        d = self.drop[1].conv(self._act(self.drop[0], h))
        if self.calibrated:
            return torch.cat([r, d], 1)         # μ, t, ℓ: no activation
        return torch.cat([torch.tanh(r), torch.tanh(d)], 1)

    def forward(self, target, cond, eps):
        """(out n×C×S×S, mu n×z, logvar n×z) with z = mu + exp(½ logvar)·eps; C = 2 (thesis:
        residual, dropout) or 3 (calibrated: μ, t, ℓ)."""
        mu, logvar = self.encode(target)
        z = mu + torch.exp(0.5 * logvar) * eps
        return self.decode(cond, z), mu, logvar

    @staticmethod
    def kl_dims(mu, logvar):
        """KL_j = (1/n) Σ_samples −½(1 + log σ²_j − μ_j² − σ²_j), per latent dimension j."""
        return torch.mean(-0.5 * (1 + logvar - mu * mu - torch.exp(logvar)), 0)

    def ln_sigma(self, out):
        """Calibrated: ln σ = ln sigma0 + clamp(t, −10, 10) of out (n×3×S×S), n×S×S; the
        gradient is 0 where t is outside the clamp."""
        return math.log(self.config["sigma0"]) + torch.clamp(out[:, 1], -T_CLAMP, T_CLAMP)

    def loss(self, out, target, mu, logvar):
        """vae.h. Thesis: total = λ·MSE(res) + MSE(drop) + β·KL/(2S²), KL the batch mean of the
        per-sample sum. Calibrated: total = (1/(n·S²)) Σ (c + g) + β·Σ_j max(KL_j, free_bits)/S²,
        residual_mse the mean g over valid pixels, dropout_mse the mean c. A dict of 0-dim
        tensors (total differentiable); kl_active: dimensions with KL_j >= 0.01 (both)."""
        if self.calibrated:
            return self._loss_calibrated(out, target, mu, logvar)
        c = self.config
        s = c["size"]
        res = torch.mean((out[:, 0] - target[:, 0]) ** 2)
        drop = torch.mean((out[:, 1] - target[:, 1]) ** 2)
        kl = torch.mean(torch.sum(-0.5 * (1 + logvar - mu * mu - torch.exp(logvar)), 1))
        total = c["lambda"] * res + drop + c["beta"] * kl / (2.0 * s * s)
        kl_active = (self.kl_dims(mu, logvar).detach() >= KL_ACTIVE).sum().to(torch.float64)
        return {"total": total, "residual_mse": res, "dropout_mse": drop, "kl": kl, "kl_active": kl_active}

    def _loss_calibrated(self, out, target, mu, logvar):
        c = self.config
        n, s = out.shape[0], c["size"]
        r = target[:, 0]
        y = (target[:, 1] > 0).to(out.dtype)            # dropped out: the soft label above 0
        m = 1 - y                                       # valid
        ln_sigma = self.ln_sigma(out)
        g = m * (0.5 * ((r - out[:, 0]) * torch.exp(-ln_sigma)) ** 2 + ln_sigma + 0.5 * math.log(2 * math.pi))
        # softplus(ℓ) − y·ℓ, in its overflow-free form (max(ℓ, 0) − y·ℓ + log(1 + e^−|ℓ|))
        bce = F.binary_cross_entropy_with_logits(out[:, 2], y, reduction="none")
        kl_j = self.kl_dims(mu, logvar)
        total = (bce.sum() + g.sum()) / (n * s * s) + c["beta"] * torch.clamp_min(kl_j, c["free_bits"]).sum() / (s * s)
        return {"total": total, "residual_mse": g.sum() / m.sum().clamp_min(1), "dropout_mse": bce.mean(),
                "kl": kl_j.sum(), "kl_active": (kl_j.detach() >= KL_ACTIVE).sum().to(torch.float64)}

    def optimizer(self):
        c = self.config
        return torch.optim.Adam(self.parameters(), lr=c["lr"], betas=(c["beta1"], c["beta2"]),
                                eps=c["adam_eps"], weight_decay=0)

    def train_step(self, opt, cond, target, eps):
        """rsd_vae_train_step: training-mode forward, loss, backward, Adam. Losses as floats."""
        self.train()
        opt.zero_grad(set_to_none=False)
        out, mu, logvar = self(target, cond, eps)
        L = self.loss(out, target, mu, logvar)
        L["total"].backward()
        opt.step()
        return {k: float(v) for k, v in L.items()}

    def generate(self, cond, z):
        """rsd_vae_generate: decoder only, BN on running averages; n×C×S×S (C = out_channels)."""
        was = self.training
        self.eval()
        with torch.no_grad():
            out = self.decode(cond, z)
        self.train(was)
        return out

    def sample_noise(self, out, generator=None):
        """A frame of noise from generate()'s out at the network's resolution: (residual n×S×S
        in target units, 0 where dropped; dropped n×S×S bool). Thesis: the residual head as it
        is, dropped where the dropout head > 0. Calibrated (vae.h): dropped ~ Bernoulli(sigmoid
        ℓ), residual ~ N(μ, σ²). (The daemon draws at the camera's resolution after resizing ℓ,
        ln σ and μ, daemon/vae/vae_gen.h; this is the same draw without the resize.)"""
        with torch.no_grad():
            if not self.calibrated:
                dropped = out[:, 1] > 0
                return torch.where(dropped, torch.zeros_like(out[:, 0]), out[:, 0]), dropped
            u = torch.rand(out[:, 2].shape, generator=generator, dtype=out.dtype, device=out.device)
            dropped = u < torch.sigmoid(out[:, 2])
            e = torch.randn(out[:, 0].shape, generator=generator, dtype=out.dtype, device=out.device)
            residual = out[:, 0] + torch.exp(self.ln_sigma(out)) * e
            return torch.where(dropped, torch.zeros_like(residual), residual), dropped


# ---- safetensors ----

_DT = {
    "F64": (np.float64, torch.float64), "F32": (np.float32, torch.float32),
    "F16": (np.float16, torch.float16), "I64": (np.int64, torch.int64),
    "I32": (np.int32, torch.int32), "I16": (np.int16, torch.int16),
    "I8": (np.int8, torch.int8), "U8": (np.uint8, torch.uint8), "BOOL": (np.bool_, torch.bool),
}
_NAME = {v[1]: k for k, v in _DT.items()}


def st_dumps(tensors, metadata=None):
    """bytes of a safetensors file: tensors {name: torch.Tensor or np.ndarray}, metadata
    {str: str}. Tensors in the given order, header padded with spaces to 8 bytes."""
    header, blobs, off = {}, [], 0
    if metadata:
        for k, v in metadata.items():
            if not isinstance(v, str):
                raise TypeError("metadata value of %r is not a string" % k)
        header["__metadata__"] = dict(metadata)
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor):
            dt = _NAME[t.dtype]
            a = t.detach().cpu().contiguous().numpy()
        else:
            a = np.ascontiguousarray(t)
            dt = next(k for k, v in _DT.items() if v[0] == a.dtype.type)
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": dt, "shape": list(a.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def st_loads(buf):
    """(tensors {name: torch.Tensor}, metadata {str: str}) of safetensors bytes."""
    if len(buf) < 8:
        raise ValueError("safetensors: shorter than its header length")
    (n,) = struct.unpack_from("<Q", buf, 0)
    if n > len(buf) - 8:
        raise ValueError("safetensors: header length %d beyond the file" % n)
    header = json.loads(bytes(buf[8:8 + n]).decode())
    meta = header.pop("__metadata__", None) or {}
    data = memoryview(buf)[8 + n:]
    out = {}
    for name, d in header.items():
        npdt, _ = _DT[d["dtype"]]
        b, e = d["data_offsets"]
        shape = tuple(d["shape"])
        count = int(np.prod(shape)) if shape else 1
        if e - b != count * np.dtype(npdt).itemsize or e > len(data):
            raise ValueError("safetensors: tensor %s: bad data offsets" % name)
        a = np.frombuffer(data[b:e], dtype=np.dtype(npdt).newbyteorder("<")).reshape(shape)
        out[name] = torch.from_numpy(a.astype(npdt, copy=True))
    return out, meta


def save_file(tensors, path, metadata=None):
    with open(path, "wb") as f:
        f.write(st_dumps(tensors, metadata))


def load_file(path):
    """safetensors.torch.load_file with the metadata: (tensors, metadata)."""
    with open(path, "rb") as f:
        return st_loads(f.read())


def export_metadata(model, step=0, user=None):
    m = {"format": FORMAT, "config": json.dumps(model.config), "step": str(int(step))}
    if user is not None:
        m["user"] = user
    return m


def save_model(model, path, step=0, user=None):
    """The PyTorch export: F32 state_dict (num_batches_tracked as I64 scalars), loadable by
    rsd_vae_load."""
    sd = {}
    for k, v in model.state_dict().items():
        sd[k] = v.detach().to(torch.int64 if k.endswith("num_batches_tracked") else torch.float32)
    save_file(sd, path, export_metadata(model, step, user))


def load_model(path, config=None, dtype=torch.float32):
    """A model from a C checkpoint or export (strict load; adam.* tensors ignored)."""
    t, meta = load_file(path)
    if config is None:
        if "config" not in meta:
            raise ValueError("%s: no config in __metadata__ and none given" % path)
        config = json.loads(meta["config"])
    m = RsdVae(config).to(dtype)
    sd = {k: v for k, v in t.items() if not k.startswith("adam.")}
    ref = m.state_dict()
    for k, v in sd.items():
        if k in ref:
            sd[k] = v.to(ref[k].dtype)
    m.load_state_dict(sd, strict=True)
    return m, meta


def _check_export(argv):
    m, meta = load_model(argv[0], dtype=torch.float64)
    print("loaded %s strict: %d tensors, format %s, step %s" % (argv[0], len(m.state_dict()),
                                                                  meta.get("format"), meta.get("step")))
    if meta.get("format") != FORMAT:
        print("bad format %r" % meta.get("format"))
        return 1
    if len(argv) >= 3:
        ref, _ = load_file(argv[1])
        worst, wname = 0.0, None
        for k, v in m.state_dict().items():
            if k.endswith("num_batches_tracked"):
                continue
            r = ref[argv[2] + k].to(torch.float64)
            d = float((v - r).abs().max())
            if d > worst:
                worst, wname = d, k
        print("max |export - reference| %.3g (%s)" % (worst, wname))
        if worst > 1e-4:
            return 1
    if len(argv) >= 4:
        bad = [k for k, v in m.state_dict().items() if k.endswith("num_batches_tracked") and int(v) != int(argv[3])]
        if bad:
            print("num_batches_tracked != %s: %s" % (argv[3], ", ".join(bad)))
            return 1
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "check-export":
        sys.exit(_check_export(sys.argv[2:]))
    sys.exit(__doc__)
