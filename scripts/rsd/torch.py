"""rsd.torch: online augmentation from rsdd as a PyTorch dataset.

    import torch.utils.data
    import rsd.torch

    ds = rsd.torch.AugmentDataset("/run/rsd/rsd.sock", "rig", label="lab", width=128, height=96)
    loader = torch.utils.data.DataLoader(ds, batch_size=32, num_workers=2)
    for item in loader:
        loss = criterion(net(item["depth"], item["valid"], item["color"]), item["clean"])

This is the only module of rsd that imports torch; `import rsd` works without it.
"""
import os

import torch
import torch.utils.data

import rsd

__all__ = ["AugmentDataset"]


class AugmentDataset(torch.utils.data.IterableDataset):
    """An endless stream of augmented samples from rsdd (rsd.augment_batches), one item per
    sample, ready for the default collate.

    AugmentDataset(socket_path=None, generator="naive", scenes=None, label=None, batch=8,
                   width=None, height=None, seed=1, rank=0, world=1, lookahead=4, gt=None,
                   max_batches=None, timeout=60.0)

    Each item is a dict of tensors:

        depth   float32 [1, H, W]  the generator's noisy depth in metres, 0 where dropped
        clean   float32 [1, H, W]  the depth the noise was added to (proxy GT, or the
                                   simulator's truth with gt="truth"), 0 = hole
        color   float32 [3, H, W]  RGB in [0, 1] (the scene's colour median)
        valid   bool    [1, H, W]  depth > 0
        index   int64              the sample's global index g (unique within a seed)
        scene   int64              the scene it was made from

    The connection is made in __iter__, not here, so the dataset pickles into DataLoader
    worker processes, and each iteration (each epoch, in each worker) opens a stream of its
    own and closes it when the iteration ends or is abandoned. Iterating again starts the
    same stream again: the items are a function of seed, so change seed for new samples.

    Sharding: in DataLoader worker w of n (torch.utils.data.get_worker_info()) the stream is
    opened with rank = rank * n + w and world = world * n, so with `rank`/`world` set to the
    distributed rank and world size every worker of every process gets a disjoint share of
    the one stream the seed defines (samples g with g mod world*n == rank*n + w).

    Parameters are those of rsd.augment_batches, with socket_path (None:
    rsd.default_socket_path()) in place of client_or_path. `batch` is the daemon-side
    transfer unit (samples per augment.next), independent of the DataLoader's batch_size;
    max_batches limits the transfers per worker (None: endless). timeout is the
    connection's per-read timeout in seconds. transport="shm" takes the batches from shared
    memory (one copy each, in this process, instead of the socket's two).
    """

    def __init__(self, socket_path=None, generator="naive", scenes=None, label=None, batch=8,
                 width=None, height=None, seed=1, rank=0, world=1, lookahead=4, gt=None,
                 max_batches=None, timeout=60.0, transport="socket"):
        super().__init__()
        if (width is None) != (height is None):
            raise ValueError("width and height go together")
        if world < 1 or not 0 <= rank < world:
            raise ValueError("need 0 <= rank < world (rank %r, world %r)" % (rank, world))
        self.socket_path = os.fspath(socket_path) if socket_path is not None else None
        self.generator = generator
        self.scenes = list(scenes) if scenes is not None else None
        self.label = label
        self.batch = batch
        self.width, self.height = width, height
        self.seed = seed
        self.rank, self.world = rank, world
        self.lookahead = lookahead
        self.gt = gt
        self.max_batches = max_batches
        self.timeout = timeout
        self.transport = transport

    def shard(self):
        """(rank, world) of the stream this process or worker reads."""
        info = torch.utils.data.get_worker_info()
        n, w = (info.num_workers, info.id) if info is not None else (1, 0)
        return self.rank * n + w, self.world * n

    def __iter__(self):
        rank, world = self.shard()
        client = rsd.Client(self.socket_path, timeout=self.timeout)
        batches = rsd.augment_batches(client, self.generator, scenes=self.scenes, label=self.label,
                                      batch=self.batch, width=self.width, height=self.height,
                                      seed=self.seed, rank=rank, world=world,
                                      lookahead=self.lookahead, gt=self.gt,
                                      max_batches=self.max_batches, transport=self.transport)
        try:
            for b in batches:
                if self.transport == "shm":
                    # a slot is the daemon's again once the next batch is asked for, which
                    # can happen before a DataLoader has collated these items: own copies
                    b = {k: (v.copy() if k in rsd.AUGMENT_ARRAYS else v) for k, v in b.items()}
                # whole-batch conversions; the items are views of these tensors
                depth = torch.from_numpy(b["depth"]).unsqueeze(1)
                clean = torch.from_numpy(b["clean"]).unsqueeze(1)
                color = torch.from_numpy(b["color"]).permute(0, 3, 1, 2).float().div_(255.0)
                valid = torch.from_numpy(b["valid"]).unsqueeze(1) != 0
                for j, s in enumerate(b["samples"]):
                    yield {"depth": depth[j], "clean": clean[j], "color": color[j],
                           "valid": valid[j], "index": s["index"], "scene": s["scene"]}
        finally:
            batches.close()
            client.close()
