"""What a refactor must leave unchanged: digests of reference builds, evaluations, matches and training samples.

Runs the commands users run, on data it renders itself (and on ``../shared/data`` where present), and prints one
digest per output file (SHA-256 of its bytes; of its arrays for HDF5, whose files carry no stable bytes; of its
JSON with the wall-clock fields removed for reports). Run it on two commits and compare::

    git stash; python bench/reference_outputs.py --json /tmp/before.json; git stash pop
    python bench/reference_outputs.py --json /tmp/after.json --compare /tmp/before.json

(or run the earlier commit from a ``git worktree`` with ``OETR_SHARED_DATA`` naming ``../shared/data``).

Covered: ``datagen synth``; ``datagen build`` of the synthetic and COLMAP sources (``pairs.jsonl``,
every shard); ``oetr evaluate`` with every overlap mode on those shards and on a pairs file (``report.json``,
``pairs.jsonl``); ``oetr pairs`` and ``oetr match`` in both keypoint modes (``pairs.txt``, ``features.h5``,
``matches.h5``); the first training batches of ``training.data.ShardDataModule`` and the losses of a few
training steps of the small network.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, which otherwise breaks PNG writing)
import numpy as np

# ../shared/data, or OETR_SHARED_DATA (as the tests read it): a worktree of another commit elsewhere needs it
SHARED = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
# Fields of reports that measure wall-clock time or name this run's folders
VOLATILE = {"seconds", "elapsed", "time", "wall_s", "created", "out", "cache_dir", "duration", "timing", "timings"}


def run(*command: str, cwd: Path) -> None:
    """Run a console command of the toolkit; stop with its output if it fails."""
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def h5_digest(path: Path) -> str:
    """The digest of every dataset's name, dtype, shape and bytes, in name order (HDF5 files hold no stable bytes)."""
    import h5py

    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        names: list[str] = []
        f.visit(lambda name: names.append(name) if isinstance(f[name], h5py.Dataset) else None)
        for name in sorted(names):
            data = f[name][()]
            h.update(f"{name}|{data.dtype}|{data.shape}".encode())
            h.update(np.ascontiguousarray(data).tobytes())
    return h.hexdigest()


def strip_volatile(value):
    """A JSON value without the fields that change from run to run (times, paths of this run)."""
    if isinstance(value, dict):
        return {k: strip_volatile(v) for k, v in value.items() if not any(word in k for word in VOLATILE)}
    if isinstance(value, list):
        return [strip_volatile(v) for v in value]
    return value


def json_digest(path: Path) -> str:
    if path.suffix == ".jsonl":
        values = [strip_volatile(json.loads(line)) for line in path.read_text().splitlines() if line.strip()]
    else:
        values = strip_volatile(json.loads(path.read_text()))
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()


def tree_digests(root: Path, label: str, patterns: tuple[str, ...]) -> dict[str, str]:
    """Digests of the files under ``root`` matching ``patterns``, keyed ``label/relative path``."""
    out = {}
    for pattern in patterns:
        for path in sorted(root.rglob(pattern)):
            key = f"{label}/{path.relative_to(root)}"
            if path.suffix == ".h5":
                out[key] = h5_digest(path)
            elif path.name in ("report.json", "pairs.jsonl") and "eval" in label:
                out[key] = json_digest(path)
            else:
                out[key] = file_digest(path)
    return out


def builds(work: Path) -> dict[str, str]:
    run("datagen", "-q", "synth", "--out", "synth", "--scenes", "3", "--views", "6", "--long-side", "256", cwd=work)
    digests = tree_digests(work / "synth", "synth", ("*.jpg", "*.png", "*.h5", "*.bin", "world.json"))
    run("datagen", "-q", "build", "--source", "synthetic", "--root", "synth", "--out", "shards",
        "--pairs-per-scene", "12", "--max-size", "256", "--workers", "2", cwd=work)  # fmt: skip
    digests |= tree_digests(work / "shards", "build-synthetic", ("pairs.jsonl", "*.tar"))
    if (SHARED / "maupertuis_colmap").is_dir():
        run("datagen", "-q", "build", "--source", "colmap", "--root", str(SHARED / "maupertuis_colmap"),
            "--out", "shards-colmap", "--max-size", "320", "--workers", "2", cwd=work)  # fmt: skip
        digests |= tree_digests(work / "shards-colmap", "build-colmap", ("pairs.jsonl", "*.tar"))
    return digests


def evaluations(work: Path) -> dict[str, str]:
    run("oetr", "evaluate", "-q", "--shards", "shards", "--split", "val", "--overlap", "none,gt,model,matches",
        "--out", "eval", "--cache", "eval-cache", cwd=work)  # fmt: skip
    digests = tree_digests(work / "eval", "eval", ("report.json", "pairs.jsonl"))
    scannet = SHARED / "scannet_sample"
    if scannet.is_dir():
        run("oetr", "evaluate", "-q", "--pairs", str(scannet / "pairs_with_gt.txt"),
            "--images", str(scannet / "images"), "--overlap", "none,model", "--max-pairs", "4",
            "--out", "eval-scannet", cwd=work)  # fmt: skip
        digests |= tree_digests(work / "eval-scannet", "eval-scannet", ("report.json", "pairs.jsonl"))
    return digests


def matches(work: Path) -> dict[str, str]:
    images = work / "synth" / "Undistorted_SfM" / "synth000" / "images"
    run("oetr", "pairs", "--images", str(images), "--out", "pairs.txt", "--exhaustive", cwd=work)
    digests = {"pairs.txt": file_digest(work / "pairs.txt")}
    for mode in ("per-image", "per-pair"):
        run("oetr", "match", "-q", "--images", str(images), "--pairs", "pairs.txt", "--out", f"match-{mode}",
            "--keypoints", mode, cwd=work)  # fmt: skip
        digests |= tree_digests(work / f"match-{mode}", f"match-{mode}", ("*.h5",))
    return digests


def training(work: Path) -> dict[str, str]:
    import torch

    from training.data import ShardDataModule

    data = ShardDataModule(shards=str(work / "shards"), batch_size=4, resize=256, pad_to=256, epoch_samples=8,
                           num_workers=0, seed=0)  # fmt: skip
    data.setup("fit")
    h = hashlib.sha256()
    for batch in data.train_dataloader():
        for key in sorted(batch):
            if isinstance(batch[key], torch.Tensor):
                h.update(key.encode() + batch[key].numpy().tobytes())
    digests = {"train-batches": h.hexdigest()}
    config = Path(__file__).resolve().parents[1] / "training" / "configs" / "tiny-cpu.yaml"
    run("oetr-train", "fit", "-c", str(config), "--data.shards", "shards", "--data.epoch_samples", "32",
        "--data.batch_size", "4", "--trainer.max_epochs", "1", "--trainer.log_every_n_steps", "1",
        "--trainer.enable_progress_bar", "false", "--model.guided_val_pairs", "0",
        "--trainer.default_root_dir", "runs", "--trainer.logger.init_args.save_dir", "runs", cwd=work)  # fmt: skip
    losses = [line.split(",") for line in (work / "runs" / "metrics.csv").read_text().splitlines()]
    digests["train-losses"] = hashlib.sha256(json.dumps(losses).encode()).hexdigest()
    return digests


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the digests here")
    parser.add_argument("--compare", type=Path, help="digests of another commit: list what differs")
    parser.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temporary one)")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        digests = builds(work) | evaluations(work) | matches(work) | training(work)
    for key, value in digests.items():
        print(f"{value[:16]}  {key}")
    if args.json:
        args.json.write_text(json.dumps(digests, indent=1) + "\n")
    if args.compare:
        before = json.loads(args.compare.read_text())
        differ = sorted(k for k in before.keys() | digests.keys() if before.get(k) != digests.get(k))
        print(f"{len(digests)} outputs, {len(differ)} differ from {args.compare}")
        for key in differ:
            print(f"  differs: {key}")
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
