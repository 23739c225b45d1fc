"""What does a checkpoint cost? Save and restore the training state of an algorithm's preset.

The off-policy learners keep their replay memory in the training state, so a checkpoint of the GPU
preset holds every stored transition of every seed (``simple_arc``, 3 seeds: about 2.8 GB for
MASAC, 3.5 GB with the critical pool of the TA variants, against 0.09 GB for TA-MAPPO). The trainer
saves synchronously (crash-safe: written, renamed into place, fsynced; tamarl_jax.train.checkpoint),
so a save is time in which the device trains nothing. This script builds the state's shapes with
``jax.eval_shape`` (nothing trains), fills them with random values, and times ``Checkpointer.save`` (device
-> host copy, write, fsync) and ``Checkpointer.restore`` into the same shapes, ``--repeats`` times
each, in a temporary folder under ``--dir`` (default: the system's temporary folder; use the disk
the runs write to).

    python benchmarks/checkpoint.py --algos ta_mappo masac ta_masac --scenario simple_arc --gpu-preset

Columns: state size, median save and restore seconds, the save rate, and ``per chunk``: the save
time over the preset's compute time per chunk (``--chunk-s``, measured elsewhere; 0 leaves it out).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from tamarl_jax.train import config as tc
from tamarl_jax.train import trainer as tr
from tamarl_jax.train.checkpoint import Checkpointer
from tamarl_jax.train.run_dir import write_json_atomic


def random_like_shape(shape):
    """A concrete state of ``shape`` (a pytree of ShapeDtypeStruct) filled with random values, not
    zeros: orbax's storage compresses, and zeros would time a write of almost nothing."""
    leaves, treedef = jax.tree.flatten(shape)
    keys = jax.random.split(jax.random.key(0), len(leaves))

    def one(key, leaf):
        n = int(np.prod(leaf.shape))
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            return jax.random.split(key, max(n, 1))[:n].reshape(leaf.shape)
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            return jax.random.normal(key, leaf.shape, leaf.dtype)
        if leaf.dtype == jnp.bool_:
            return jax.random.bernoulli(key, 0.5, leaf.shape)
        return jax.random.randint(key, leaf.shape, 0, 100).astype(leaf.dtype)

    return jax.tree.unflatten(treedef, [one(k, leaf) for k, leaf in zip(keys, leaves, strict=True)])


def state_bytes(shape) -> int:
    total = 0
    for leaf in jax.tree.leaves(shape):
        itemsize = 8 if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf.dtype.itemsize
        total += int(np.prod(leaf.shape)) * itemsize
    return total


def measure(algo: str, scenario: str, gpu: bool, repeats: int, folder: str) -> dict:
    cfg = tc.preset(algo, scenario, gpu=gpu)
    _, _, loop, _ = tr.build(cfg)
    shape = jax.eval_shape(jax.vmap(loop.init), tr.seed_keys(cfg))
    state = jax.block_until_ready(random_like_shape(shape))
    run = tempfile.mkdtemp(prefix=f"ckpt_{algo}_", dir=folder)
    save_s, restore_s = [], []
    try:
        with Checkpointer(run, max_to_keep=repeats + 1) as ck:
            for i in range(repeats):
                t0 = time.perf_counter()
                ck.save(i + 1, state, {"repeat": i})
                save_s.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                restored, _ = ck.restore(i + 1, shape)
                jax.block_until_ready(restored)
                restore_s.append(time.perf_counter() - t0)
                del restored
    finally:
        shutil.rmtree(run, ignore_errors=True)
    size = state_bytes(shape)
    save = statistics.median(save_s)
    return dict(algo=algo, scenario=scenario, seeds=cfg.seeds, gpu_preset=gpu, bytes=size,
                checkpoint_every=cfg.checkpoint_every, updates_per_chunk=cfg.updates_per_chunk,
                save_s=save_s, restore_s=restore_s, save_median_s=save,
                restore_median_s=statistics.median(restore_s), save_gb_per_s=size / 1e9 / save)  # fmt: skip


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="+", default=["ta_mappo", "masac", "ta_masac"])
    ap.add_argument("--scenario", default="simple_arc")
    ap.add_argument("--gpu-preset", action="store_true", help="the GPU preset's sizes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", default=None, help="where to write (default: the system temporary folder)")
    ap.add_argument("--chunk-s", type=float, default=0.0, help="compute seconds per chunk, for 'per chunk'")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    gpu = True if args.gpu_preset else None
    rows = [measure(a, args.scenario, gpu, args.repeats, args.dir) for a in args.algos]
    device = jax.devices()[0].device_kind
    print(f"\ncheckpoints on {device} ({jax.device_count()} device(s)), {args.repeats} repeats, folder "
          f"{args.dir or tempfile.gettempdir()}")  # fmt: skip
    print(
        "| algo | preset | seeds | state GB | save s (median) | restore s (median) | save GB/s | per chunk |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        per_chunk = f"{r['save_median_s'] / args.chunk_s:.2f}x" if args.chunk_s > 0 else "-"
        preset = "GPU" if r["gpu_preset"] else "device"
        print(f"| {r['algo']} | {preset} | {r['seeds']} | {r['bytes'] / 1e9:.3f} | {r['save_median_s']:.2f} "
              f"| {r['restore_median_s']:.2f} | {r['save_gb_per_s']:.2f} | {per_chunk} |")  # fmt: skip
    if args.json:
        write_json_atomic(args.json, dict(device=device, rows=rows))
    return rows


if __name__ == "__main__":
    main()
