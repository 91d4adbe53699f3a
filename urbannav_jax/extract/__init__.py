"""Features of an official-layout UrbanNav dataset -> feature stores (docs/REFERENCE.md, 'Dataset layout').

    python -m urbannav_jax.extract --data DATA_DIR \\
        --split train=splits/train.pkl --split test_seen=splits/test_seen.pkl \\
        --split test_unseen=splits/test_unseen.pkl \\
        --text-encoder ckpt/clip-vit-base-patch32 --vision-encoder ckpt/dinov2-large \\
        --out data/urbannav [--crop 350,630] [--frames 224] [--batch-size 64] [--dtype float32|bfloat16] \\
        [--strict] [--workers 8] [--restart] [--allow-missing-frames]

writes ``<out>/<split>/`` (the store format of ``data/store.py``), so
``python train.py data.root=data data.dataset=urbannav`` trains on it. Per split:

1. Validation (``official.validate``, ``plan.py``): a trajectory with any error is skipped and
   listed in ``<out>/<split>.report.json`` (summary in ``.txt``); ``--strict`` stops at the first
   problem. A frame that passes the header check but cannot be decoded is found while encoding
   and reported the same way.
2. Encoding (``encoding.py``): frames are decoded and cropped (ImageNet normalisation, centre
   crop 350x630 by default) by Grain threads (``frames.py``), ahead of the device, into
   fixed-size batches sharded over every device (``runner.py``); the last batch is zero-padded,
   so the encoder compiles once. ``--frames S`` also keeps each frame's pixels, S x S uint8.
3. Assembly (``assemble.py``): poses, labels and the cached features stream into a
   ``StoreWriter`` in split order; identical instructions are encoded once, at ``finish()``.

Resuming (``workdir.py``): each split works in ``<out>/.<split>.extract/``, which holds the
parameters the features depend on, the plan fixed at the first run and one file per finished
trajectory. A resumed run feeds the device exactly the batches an uninterrupted one does, so the
finished store is byte-identical (same manifest) when the batch size and devices are the same.
Rerunning the same command resumes; other parameters are an error naming them (``--restart``
discards the work directory). A finished store with the same parameters is left as it is.

Sharding (``shards.py``, ``merge.py``): ``--shard I/N`` (0-based; without it, each of several
``jax.distributed`` processes takes ``process_index/process_count``) encodes only job I's
contiguous, frame-balanced share of each split's plan into ``<out>/<split>.part-I-of-N/``,
resumable the same way; ``urbannav merge-stores --out OUT`` checks that the N parts make one
complete run and assembles them into ``<out>/<split>/``, byte-identical to a single job's store.
Run as several JAX processes, process 0 merges by itself once every process has finished.
"""

from urbannav_jax.extract.assemble import REJECTED_BY_STORE
from urbannav_jax.extract.cli import build_parser, main
from urbannav_jax.extract.frames import decode_frame
from urbannav_jax.extract.merge import MergeOptions, merge_parts
from urbannav_jax.extract.options import ExtractError, ExtractOptions, SplitResult
from urbannav_jax.extract.pipeline import extract
from urbannav_jax.extract.plan import EXTRACTOR, WORK_SCHEMA, run_params
from urbannav_jax.extract.runner import Encoders, ShardedVision, load_encoders
from urbannav_jax.extract.shards import Shard, parse_shard
from urbannav_jax.extract.workdir import Plan, WorkDir

__all__ = ["EXTRACTOR", "REJECTED_BY_STORE", "WORK_SCHEMA", "Encoders", "ExtractError", "ExtractOptions",
           "MergeOptions", "Plan", "Shard", "ShardedVision", "SplitResult", "WorkDir", "build_parser", "decode_frame",
           "extract", "load_encoders", "main", "merge_parts", "parse_shard", "run_params"]
