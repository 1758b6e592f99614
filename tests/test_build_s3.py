"""Builds read from an object store: a real S3 API (``moto`` in server mode) on 127.0.0.1.

Skipped when s3fs or moto is absent (the optional extra ``oetr[s3]`` and the dev extra install them).
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

from datagen.build import BuildConfig, run_build  # noqa: E402
from datagen.cli import main as datagen_main  # noqa: E402
from oetr.cli import main as oetr_main  # noqa: E402
from oetr.shard_reader import ShardSpecError, raw_samples, resolve_shards  # noqa: E402
from training.cli import main as train_main  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "tiny-cpu.yaml"
BUCKET = "oetr-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A fresh S3 endpoint with one bucket; botocore (under s3fs) finds it through ``AWS_ENDPOINT_URL``."""
    import s3fs

    port = _free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    with pytest.MonkeyPatch.context() as env:
        env.setenv("AWS_ACCESS_KEY_ID", "testing")
        env.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        env.setenv("AWS_DEFAULT_REGION", "us-east-1")
        env.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{port}")
        s3fs.S3FileSystem.clear_instance_cache()  # an instance made before would keep its endpoint
        fs = s3fs.S3FileSystem()
        fs.mkdir(BUCKET)
        yield fs
        s3fs.S3FileSystem.clear_instance_cache()
    server.stop()


def _config(root) -> BuildConfig:
    return BuildConfig(source="synthetic", root=str(root), pairs_per_scene=6, depth_size=64, shard_size=2)


@pytest.fixture(scope="module")
def local_build(synthetic_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("s3_local")
    run_build(_config(synthetic_root), out, progress=False)
    return out


def _local_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != ".lock"}


def _objects(s3, prefix: str) -> dict[str, bytes]:
    return {name.removeprefix(f"{prefix}/"): s3.cat_file(name) for name in s3.find(prefix)}


def _byte_equal(name: str) -> bool:
    """Every file but the manifest and the done files, which hold the stages' timings."""
    return name != "manifest.json" and not name.startswith("scenes/")


def _without_seconds(done: bytes) -> dict:
    payload = json.loads(done)
    for stats in [payload.get("stats", {}), *payload.get("scenes", {}).values()]:
        stats.pop("seconds", None)
    return payload


def test_a_build_into_a_bucket_holds_the_bytes_of_a_local_build(s3, synthetic_root, local_build, tmp_path):
    url = f"s3://{BUCKET}/build"
    run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "stage")
    remote, local = _objects(s3, f"{BUCKET}/build"), _local_files(local_build)
    assert sorted(remote) == sorted(local)
    assert any(name.endswith(".tar") for name in remote)
    for name in sorted(remote):
        if _byte_equal(name):
            assert remote[name] == local[name], name
        else:
            assert _without_seconds(remote[name]) == _without_seconds(local[name]), name
    # Resumed from an empty staging folder (another machine): every scene is fetched, none rebuilt.
    manifest = run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "elsewhere")
    assert manifest["rebuilt_scenes"] == {} and _objects(s3, f"{BUCKET}/build").keys() == remote.keys()
    assert resolve_shards(url, "train").pairs == resolve_shards(local_build, "train").pairs


def test_an_interrupted_upload_leaves_no_half_shard_and_the_build_resumes(s3, synthetic_root, local_build, tmp_path):
    """The connection drops during the upload of the first scene's second shard: no object under its
    name, no done file or manifest; the next run publishes the scenes, and nothing else differs."""
    import s3fs

    prefix, url = f"{BUCKET}/interrupted", f"s3://{BUCKET}/interrupted"
    victim = sorted(_local_files(local_build))
    victim = next(n for n in victim if n.endswith("-000001.tar"))
    real_call = s3fs.S3FileSystem._call_s3

    async def dropping(self, method, *args, **kwargs):
        if method == "put_object" and kwargs.get("Key", "").endswith(victim):
            raise ConnectionError("connection reset while sending the body")
        return await real_call(self, method, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(s3fs.S3FileSystem, "_call_s3", dropping)
        with pytest.raises(ConnectionError):
            run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "stage")
    objects = _objects(s3, prefix)
    scene = victim.split("/")[-1].rsplit("-", 1)[0]
    assert victim not in objects and f"scenes/{scene}.json" not in objects and "manifest.json" not in objects
    run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "stage")
    objects = _objects(s3, prefix)
    local = _local_files(local_build)
    assert sorted(objects) == sorted(local)
    assert all(objects[n] == local[n] for n in objects if _byte_equal(n))


@pytest.fixture(scope="module")
def uploaded(s3, local_build) -> str:
    """The local build copied into the bucket, as a user would upload one."""
    s3.put(str(local_build), f"{BUCKET}/uploaded", recursive=True)
    return f"s3://{BUCKET}/uploaded"


def test_a_build_folder_url_resolves_through_its_manifest(uploaded, local_build):
    local = resolve_shards(local_build, "train")
    remote = resolve_shards(uploaded, "train")
    assert remote.pairs == local.pairs > 0
    assert [u.removeprefix(uploaded) for u in remote.urls] == [u.removeprefix(str(local_build)) for u in local.urls]
    assert resolve_shards(f"{uploaded}/train/*.tar", "train").urls == remote.urls
    assert list(map(_plain, raw_samples(remote.urls))) == list(map(_plain, raw_samples(local.urls)))


def _plain(sample: dict) -> dict:
    return {k: v for k, v in sample.items() if not k.startswith("__url")}


def test_a_url_naming_nothing_is_one_clear_error(s3):
    with pytest.raises(ShardSpecError, match="no such shard file or build folder"):
        resolve_shards(f"s3://{BUCKET}/nothing-here", "val")
    with pytest.raises(ShardSpecError, match="no shard file or build folder matches"):
        resolve_shards(f"s3://{BUCKET}/nothing-here/*.tar", "val")


def test_training_and_evaluate_read_the_bucket(uploaded, tmp_path):
    args = [
        "fit",
        "-c",
        str(CONFIG),
        f"--data.shards={uploaded}",
        "--data.num_workers=0",
        "--data.batch_size=2",
        "--data.resize=128",
        "--data.pad_to=128",
        "--data.epoch_samples=4",
        f"--trainer.default_root_dir={tmp_path / 'run'}",
        "--trainer.logger=false",
        "--trainer.enable_progress_bar=false",
        "--trainer.fast_dev_run=2",
        "--model.panel_every_n_steps=0",
        "--model.guided_val_pairs=0",
    ]
    assert train_main(args) == 0
    out = tmp_path / "evaluate"
    evaluate = ["evaluate", "--shards", uploaded, "--overlap", "none", "--long-side", "256", "--match-pictures", "0"]
    assert oetr_main([*evaluate, "--out", str(out), "-q"]) == 0
    assert any(out.iterdir())
    assert oetr_main([*evaluate, "--split", "train", "--out", str(tmp_path / "train"), "-q"]) == 0  # a URL's splits


def test_datagen_build_takes_a_url_for_out(s3, synthetic_root, local_build, tmp_path):
    source = ["--source", "synthetic", "--root", str(synthetic_root)]
    settings = ["--pairs-per-scene", "6", "--depth-size", "64", "--shard-size", "2"]
    url = f"s3://{BUCKET}/cli"
    assert datagen_main(["-q", "build", *source, "--out", url, "--stage", str(tmp_path / "stage"), *settings]) == 0
    objects, local = _objects(s3, f"{BUCKET}/cli"), _local_files(local_build)
    assert sorted(objects) == sorted(local)
    assert all(objects[n] == local[n] for n in objects if _byte_equal(n))
