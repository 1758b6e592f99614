"""``datagen build`` on a two-node Ray cluster made on this machine, beside the local process pool.

    python bench/ray_cluster.py [--scenes 4] [--views 12] [--long-side 800]

Renders synthetic scenes (in a temporary folder), builds them with the local pool (``--workers 2``), then
starts a Ray cluster of two nodes with one CPU each (``ray start --head`` and ``ray start --address``, as
on a real cluster) and builds the same scenes with ``--executor ray --ray-address``. Prints which node
ran which scene, whether the two builds are byte-identical (``pairs.jsonl`` and every shard), and the
wall time of each with their ratio (Ray's overhead; the cluster's start-up is timed apart). The
cluster is stopped at the end, also on failure.
"""

from __future__ import annotations

import argparse
import filecmp
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from datagen.build.run import BuildSettings, run_build
from datagen.synth.generate import SynthSettings, write_synthetic


class NodeLog(logging.Handler):
    """Collects the executor's ``scene ... ran on node ...`` messages."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.nodes: dict[str, str] = {}

    def emit(self, record: logging.LogRecord) -> None:
        if record.getMessage().startswith("scene ") and " ran on node " in record.getMessage():
            scene, node = record.args
            self.nodes[scene] = node


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ray_command(*args: str, temp: Path) -> None:
    ray = str(Path(sys.executable).with_name("ray"))  # the venv's own, beside its python
    subprocess.run([ray, *args], check=True, capture_output=True, env={**os.environ, "RAY_TMPDIR": str(temp)})


def same_output(a: Path, b: Path) -> bool:
    def files(root: Path) -> list[Path]:
        return [*sorted(p.relative_to(root) for p in root.rglob("*.tar")), Path("pairs.jsonl")]

    return files(a) == files(b) and all(filecmp.cmp(a / f, b / f, shallow=False) for f in files(a))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--long-side", type=int, default=800, help="image long side of the synthetic scenes")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    node_log = NodeLog()
    logging.getLogger("datagen").addHandler(node_log)
    logging.getLogger("datagen").setLevel(logging.INFO)
    with tempfile.TemporaryDirectory(dir="/tmp", prefix="rc") as tmp:  # short: Ray's socket paths
        tmp = Path(tmp)
        synth = SynthSettings(scenes=args.scenes, views=args.views, long_side=args.long_side, seed=0)
        write_synthetic(tmp / "scenes", synth, progress=False, workers=2)
        config = BuildSettings(source="synthetic", root=str(tmp / "scenes"), pairs_per_scene=40, val_scenes=[])
        start = time.perf_counter()
        run_build(config, tmp / "local", workers=2, progress=False)
        local_s = time.perf_counter() - start

        port, temp = free_port(), tmp / "ray"
        start = time.perf_counter()
        try:
            ray_command("start", "--head", f"--port={port}", "--num-cpus=1", "--include-dashboard=false", temp=temp)
            ray_command("start", f"--address=127.0.0.1:{port}", "--num-cpus=1", temp=temp)
            cluster_s = time.perf_counter() - start
            start = time.perf_counter()
            run_build(config, tmp / "ray-out", executor="ray", ray_address=f"127.0.0.1:{port}", progress=False)
            ray_s = time.perf_counter() - start
        finally:
            ray_command("stop", "--force", temp=temp)
        identical = same_output(tmp / "local", tmp / "ray-out")

    print(f"{args.scenes} scenes x {args.views} views, long side {args.long_side}")
    nodes = sorted(set(node_log.nodes.values()))
    for scene, node in sorted(node_log.nodes.items()):
        print(f"  {scene}: node {nodes.index(node) + 1} ({node[:12]})")
    print(f"nodes used: {len(nodes)} of 2")
    print(f"output byte-identical to the local build: {identical}")
    print(f"local pool (2 workers) {local_s:.1f} s; Ray, 2 nodes x 1 CPU {ray_s:.1f} s "
          f"(ratio {ray_s / local_s:.2f}); cluster start-up {cluster_s:.1f} s")  # fmt: skip


if __name__ == "__main__":
    main()
