#!/usr/bin/python3
"""Trains a small depth denoiser on rsdd's online augmentation, end to end.

rsdd makes the training data while the network trains: every batch is the clean depth of
a processed scene with fresh noise from a noise generator (augment.open and augment.next
in proto/PROTOCOL.md), read through rsd.torch.AugmentDataset and a DataLoader. The network,
a few 3x3 convolutions with growing dilation, maps (noisy depth, its validity mask, colour)
to the clean depth: a learned correction of the noisy depth on valid pixels, and of a local
mean of the valid depth on the holes. The loss is the L1 error in metres on the pixels
whose clean depth is known (clean > 0), holes of the noisy input included, so the network
learns to fill and to denoise (in a few hundred steps the gain is almost all in the holes).

The loss is printed every --log-every steps (the mean over those steps, next to the noisy
input's own error on the same batches). At the end the network and the noisy input are
scored on a held-out batch drawn from a stream of another seed, on all known pixels, on
the valid input pixels and on the input's holes: the network must have the lower L1 error
on all known pixels.
"""
EPILOG = """\
examples:
  train_denoiser.py                                  naive noise, every processed scene
  train_denoiser.py --generator rig --label lab      a fitted noise model, scenes labelled "lab"
  train_denoiser.py --size 64x48 --steps 30          a quick check

environment:
  RSD_SOCKET  the default for --socket

exit status:
  0  done, and the network beats its noisy input on the held-out batch
  1  rsdd answered an error (no such model or scene, a scene not processed, ...)
  2  cannot connect to rsdd, or the connection broke
  3  usage error
  4  the network does not beat its noisy input on the held-out batch
"""
import sys

sys.dont_write_bytecode = True
import argparse
import os
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
import rsd  # noqa: E402

try:
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
    import torch.utils.data
    import rsd.torch as rsd_torch
except ImportError as e:
    sys.exit("train_denoiser: needs PyTorch (apt-get install python3-torch): %s" % e)

EXIT_DAEMON, EXIT_CONNECT, EXIT_USAGE, EXIT_NOT_BETTER = 1, 2, 3, 4
DEPTH_SCALE = 4.0   # metres to the network's units: indoor scenes sit around 0.5..5 m


class Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, "%s: error: %s\n" % (self.prog, message))


def size_arg(s):
    try:
        w, h = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError("expected WIDTHxHEIGHT, e.g. 128x96, not %r" % s)
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError("at least 8x8")
    return w, h


def positive(s):
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return v


def parse_args(argv):
    ap = Parser(prog="train_denoiser.py", description=__doc__, epilog=EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--socket", default=rsd.default_socket_path(), metavar="PATH",
                    help="rsdd's socket (default: $RSD_SOCKET, else /run/rsd/rsd.sock if it exists, "
                         "else $XDG_RUNTIME_DIR/rsd.sock; here %(default)s)")
    ap.add_argument("--generator", default="naive", metavar="NAME",
                    help='the noise: a model name ("rig", "rig@3"; physical or VAE) or "naive" '
                         "(random dropout and Gaussian noise; default)")
    sel = ap.add_mutually_exclusive_group()
    sel.add_argument("--label", help="train on the processed scenes with this label (default: all)")
    sel.add_argument("--scenes", metavar="ID,ID,...", type=lambda s: [int(x) for x in s.split(",") if x],
                     help="train on these scene ids")
    ap.add_argument("--gt", choices=("proxy", "truth"),
                    help="the clean target: the consolidation's proxy ground truth (default) or, for "
                         "simulated scenes, the simulator's true depth")
    ap.add_argument("--size", type=size_arg, default=(128, 96), metavar="WxH",
                    help="the size the daemon resizes samples to (default 128x96)")
    ap.add_argument("--steps", type=positive, default=200, metavar="N", help="optimiser steps (default %(default)s)")
    ap.add_argument("--batch", type=positive, default=8, metavar="N", help="samples per step (default %(default)s)")
    ap.add_argument("--transfer-batch", type=positive, default=8, metavar="N",
                    help="samples per augment.next, 1..64 (default %(default)s)")
    ap.add_argument("--held", type=positive, default=32, metavar="N",
                    help="samples in the held-out batch, 1..64 (default %(default)s)")
    ap.add_argument("--lr", type=float, default=3e-3, help="Adam's learning rate (default %(default)s)")
    ap.add_argument("--channels", type=positive, default=16, metavar="N", help="the network's width (default %(default)s)")
    ap.add_argument("--seed", type=int, default=1, metavar="N",
                    help="the stream's seed and the network's initialisation (default 1); the held-out "
                         "batch comes from seed + 1000003")
    ap.add_argument("--workers", type=int, default=0, metavar="N",
                    help="DataLoader worker processes, each with its own connection and share of the "
                         "stream (default 0: the daemon generates ahead anyway)")
    ap.add_argument("--threads", type=positive, metavar="N", help="torch threads (default: torch's choice)")
    ap.add_argument("--log-every", type=positive, default=20, metavar="N",
                    help="print the loss every N steps (default %(default)s)")
    ap.add_argument("--save", metavar="FILE", help="write the trained network's state_dict to FILE")
    a = ap.parse_args(argv)
    if a.transfer_batch > 64 or a.held > 64:
        ap.error("--transfer-batch and --held are at most 64 (augment.open's batch)")
    if a.workers < 0:
        ap.error("--workers must be at least 0")
    return a


def hole_fill(depth, valid, sizes=(5, 15, 45)):
    """The valid depth's local mean (normalised convolution: box filter of depth*valid over
    box filter of valid) at the smallest box size that reaches a valid pixel; 0 where none
    does. A fixed first guess for the holes, refined by the network."""
    v = valid.float()
    out = torch.zeros_like(depth)
    todo = torch.ones_like(v, dtype=torch.bool)
    for k in sizes:
        num = F.avg_pool2d(depth * v, k, stride=1, padding=k // 2, count_include_pad=False)
        den = F.avg_pool2d(v, k, stride=1, padding=k // 2, count_include_pad=False)
        hit = todo & (den > 1e-6)
        out = torch.where(hit, num / den.clamp_min(1e-6), out)
        todo = todo & ~hit
    return out


class Denoiser(nn.Module):
    """(noisy depth, valid, colour) -> clean depth. Valid pixels get the noisy depth plus a
    learned correction; holes get hole_fill()'s first guess plus a learned correction. The
    corrections come from 3x3 convolutions with dilations 1, 2, 4, 8 and 1 (a 33-pixel
    receptive field) over noisy depth, validity, colour and the first guess; the last layer
    starts at zero, so the untrained network is the noisy input with its holes filled."""

    def __init__(self, ch=16):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(6, ch, 3, padding=1)] +
                                   [nn.Conv2d(ch, ch, 3, padding=d, dilation=d) for d in (2, 4, 8)])
        self.out = nn.Conv2d(ch, 2, 3, padding=1)   # correction on valid pixels, on holes
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, depth, valid, color):
        d = depth / DEPTH_SCALE
        fill = hole_fill(d, valid)
        x = torch.cat([d, valid.float(), color, fill], 1)
        for conv in self.convs:
            x = F.relu(conv(x))
        corr = self.out(x)
        pred = torch.where(valid, d + corr[:, :1], fill + corr[:, 1:])
        return pred * DEPTH_SCALE


def masked_l1(pred, clean):
    """Mean |pred - clean| in metres over the pixels whose clean depth is known."""
    m = clean > 0
    return (pred - clean).abs()[m].mean() if m.any() else pred.sum() * 0


def dataset(a, seed, batch, max_batches=None):
    w, h = a.size
    return rsd_torch.AugmentDataset(a.socket, a.generator, scenes=a.scenes, label=a.label, batch=batch,
                                    width=w, height=h, seed=seed, gt=a.gt, max_batches=max_batches)


def held_batch(a):
    items = list(dataset(a, a.seed + 1000003, a.held, max_batches=1))
    return torch.utils.data.default_collate(items)


def train(a):
    torch.manual_seed(a.seed)
    if a.threads:
        torch.set_num_threads(a.threads)
    net = Denoiser(a.channels)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    loader = torch.utils.data.DataLoader(dataset(a, a.seed, a.transfer_batch), batch_size=a.batch,
                                         num_workers=a.workers)
    w, h = a.size
    print("training on %s noise at %dx%d: %d steps of %d samples (socket %s)"
          % (a.generator, w, h, a.steps, a.batch, a.socket), flush=True)
    t0 = time.monotonic()
    run_net = run_noisy = 0.0
    n = 0
    step = 0
    for item in loader:
        pred = net(item["depth"], item["valid"], item["color"])
        loss = masked_l1(pred, item["clean"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        run_net += loss.item()
        run_noisy += masked_l1(item["depth"], item["clean"]).item()
        n += 1
        if step % a.log_every == 0 or step == a.steps:
            el = time.monotonic() - t0
            print("step %4d/%d  loss %.4f m  (noisy input %.4f m)  %.1f samples/s"
                  % (step, a.steps, run_net / n, run_noisy / n, step * a.batch / el), flush=True)
            run_net = run_noisy = 0.0
            n = 0
        if step >= a.steps:
            break
    del loader   # the loop's iterator is gone: its stream is closed, its workers stopped
    if a.save:
        torch.save(net.state_dict(), a.save)

    held = held_batch(a)
    net.eval()
    with torch.no_grad():
        pred = net(held["depth"], held["valid"], held["color"])
    clean, valid = held["clean"], held["valid"]
    known = clean > 0
    rows = [("all known pixels", known), ("valid input pixels", known & valid), ("input holes", known & ~valid)]
    print("held-out batch: %d samples, seed %d, %.1f s of training" % (clean.shape[0], a.seed + 1000003,
                                                                       time.monotonic() - t0))
    print("  %-20s %12s %12s %8s" % ("L1 (m) on", "noisy input", "network", "pixels"))
    for name, m in rows:
        if m.any():
            print("  %-20s %12.4f %12.4f %8d" % (name, (held["depth"] - clean).abs()[m].mean().item(),
                                                (pred - clean).abs()[m].mean().item(), int(m.sum())))
    l_noisy = masked_l1(held["depth"], clean).item()
    l_net = masked_l1(pred, clean).item()
    if l_net < l_noisy:
        print("the network beats its noisy input: L1 %.4f m against %.4f m (%.0f%% lower)"
              % (l_net, l_noisy, 100 * (1 - l_net / l_noisy)))
        return 0
    print("the network does NOT beat its noisy input: L1 %.4f m against %.4f m" % (l_net, l_noisy))
    return EXIT_NOT_BETTER


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return train(a)
    except rsd.RpcError as e:
        print("train_denoiser: %s" % e, file=sys.stderr)
        return EXIT_DAEMON
    except OSError as e:   # cannot connect, connection lost, timed out
        print("train_denoiser: %s: %s" % (a.socket, e), file=sys.stderr)
        return EXIT_CONNECT


if __name__ == "__main__":
    sys.exit(main())
