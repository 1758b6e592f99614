"""Builds read from an object store: a real S3 API (``moto`` in server mode) on 127.0.0.1.

Skipped when s3fs or moto is absent (the optional extra ``oetr[s3]`` and the dev extra install them).
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

from datagen.build.run import BuildSettings, run_build  # noqa: E402
from datagen.cli.main import main as datagen_main  # noqa: E402
from datagen.errors import BadInputError  # noqa: E402
from datagen.report.stats import read_records  # noqa: E402
from oetr.cli.main import main as oetr_main  # noqa: E402
from oetr.data.shard_samples import raw_samples  # noqa: E402
from oetr.data.shard_specs import ShardSpecError, resolve_shards  # noqa: E402
from training.cli import main as train_main  # noqa: E402

CONFIG = Path(__file__).resolve().parents[3] / "training" / "configs" / "tiny-cpu.yaml"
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


def _config(root) -> BuildSettings:
    return BuildSettings(source="synthetic", root=str(root), pairs_per_scene=6, depth_size=64, shard_size=2)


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
    # Resumed from an empty staging folder (another machine): every scene is kept, none rebuilt.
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


def _fit_args(shards: str, tmp_path, *flags: str) -> list[str]:
    """``oetr-train fit`` of the tiny CPU config on ``shards``, small and quiet, plus ``flags``."""
    return [
        "fit",
        "-c",
        str(CONFIG),
        f"--data.shards={shards}",
        "--data.batch_size=2",
        "--data.resize=128",
        "--data.pad_to=128",
        "--data.epoch_samples=4",
        f"--trainer.default_root_dir={tmp_path / 'run'}",
        "--trainer.logger=false",
        "--trainer.enable_progress_bar=false",
        "--model.panel_every_n_steps=0",
        "--model.guided_val_pairs=0",
        *flags,
    ]


def test_training_and_evaluate_read_the_bucket(uploaded, tmp_path):
    assert train_main(_fit_args(uploaded, tmp_path, "--data.num_workers=0", "--trainer.fast_dev_run=2")) == 0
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


def test_training_reads_the_bucket_in_loader_workers(uploaded, tmp_path):
    """A few steps of `oetr-train fit` with two loader worker processes, over two epochs: each worker
    opens the bucket itself (fsspec's filesystems are not fork-safe; a worker makes its own)."""
    import s3fs

    log, real_call = tmp_path / "s3-calls.log", s3fs.S3FileSystem._call_s3

    async def logged(self, method, *args, **kwargs):
        # One line per request, appended by whichever process makes it (the loader workers are forked with
        # this patch): the caller, the process that made the filesystem, the request and its key.
        with log.open("a") as f:
            f.write(f"{os.getpid()} {self._pid} {method} {kwargs.get('Key', '')}\n")
        return await real_call(self, method, *args, **kwargs)

    # Two epochs: the loaders' workers are forked again for the second.
    epochs = ["--trainer.max_epochs=2", "--trainer.limit_val_batches=2"]
    fit = _fit_args(uploaded, tmp_path, "--data.num_workers=2", *epochs)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(s3fs.S3FileSystem, "_call_s3", logged)
        assert train_main(fit) == 0
    calls = [line.split(" ") for line in log.read_text().splitlines()]
    assert all(caller == maker for caller, maker, _, _ in calls), "a process used a filesystem made by another"
    readers = {int(caller) for caller, _, method, key in calls if method == "get_object" and key.endswith(".tar")}
    # Shards are read in workers only: two per training epoch, one for each validation (the sanity check too).
    assert os.getpid() not in readers and len(readers) == 2 * 2 + 3, sorted(readers)


def test_loader_workers_read_their_own_streams_from_the_bucket(uploaded, local_build):
    """Each of two worker processes reads samples of the bucket's shards (none skipped), and the
    validation loader's worker reads every validation pair once."""
    from training.data import ShardDataModule

    data = ShardDataModule(uploaded, batch_size=2, resize=128, pad_to=128, epoch_samples=8, num_workers=2)
    records = [json.loads(line) for line in (local_build / "pairs.jsonl").read_text().splitlines()]
    train = list(data.train_dataloader())
    assert len(train) == 4 and all(int(b["skipped"]) == 0 and all(b["valid"]) for b in train)
    assert {k for b in train for k in b["key"]} <= {r["key"] for r in records if r["split"] == "train"}
    val = [k for b in data.val_dataloader() for k, valid in zip(b["key"], b["valid"], strict=True) if valid]
    assert sorted(val) == sorted(r["key"] for r in records if r["split"] == "val")


def _calls(patch) -> list[tuple[str, str]]:
    """Record every S3 request s3fs makes from now on: ``(method, key)``."""
    import s3fs

    calls, real_call = [], s3fs.S3FileSystem._call_s3

    async def recording(self, method, *args, **kwargs):
        calls.append((method, kwargs.get("Key", "")))
        return await real_call(self, method, *args, **kwargs)

    patch.setattr(s3fs.S3FileSystem, "_call_s3", recording)
    return calls


def _same_build(objects: dict[str, bytes], local: dict[str, bytes]) -> None:
    """The objects are the local build's: names, bytes, and done files and manifest but for timings and
    the manifest's note of rebuilt scenes."""
    assert sorted(objects) == sorted(local)
    for name in sorted(objects):
        if _byte_equal(name):
            assert objects[name] == local[name], name
        else:
            remote, here = _without_seconds(objects[name]), _without_seconds(local[name])
            remote.pop("rebuilt_scenes", None), here.pop("rebuilt_scenes", None)
            assert remote == here, name


def _scene(shard: str) -> str:
    return shard.split("/")[-1].rsplit("-", 1)[0]  # train/synth000-000001.tar -> synth000


def test_a_resume_from_an_empty_stage_trusts_the_shards_at_their_recorded_size(
    s3, synthetic_root, local_build, tmp_path
):
    """Another machine fetches the done files only (no shard); a shard cut short at the URL, or gone,
    has its scene built again (logged in the manifest), and the URL ends as a local build."""
    prefix, url = f"{BUCKET}/resume", f"s3://{BUCKET}/resume"
    run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "first")
    before = _objects(s3, prefix)
    with pytest.MonkeyPatch.context() as patch:
        calls = _calls(patch)
        manifest = run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "second")
    assert manifest["rebuilt_scenes"] == {} and _objects(s3, prefix) == before
    assert not [key for method, key in calls if key.endswith(".tar")], "a shard was fetched, asked about or sent"
    assert not list((tmp_path / "second").rglob("*.tar"))
    assert {key.removeprefix("resume/") for method, key in calls if method == "get_object"} >= {
        f"scenes/{scene}.json" for scene in manifest["scenes"]
    }
    # Damage at the URL: one scene's shard cut short, another scene's shard gone.
    shards = sorted(n for n in before if n.endswith(".tar"))
    cut = shards[0]
    gone = next(name for name in shards if _scene(name) != _scene(cut))
    s3.pipe(f"{prefix}/{cut}", before[cut][: len(before[cut]) // 2])
    s3.rm(f"{prefix}/{gone}")
    manifest = run_build(_config(synthetic_root), url, progress=False, stage=tmp_path / "third")
    assert manifest["rebuilt_scenes"] == {
        _scene(cut): {cut: "remote-shard-size"},
        _scene(gone): {gone: "missing-remote-shard"},
    }
    _same_build(_objects(s3, prefix), _local_files(local_build))


def test_overwrite_replaces_the_build_at_the_url(s3, synthetic_root, tmp_path, capsys):
    """Another configuration at a URL is refused in one line naming the URL's build.json, also from a
    staging folder that holds a build of that configuration; with --overwrite the old objects go and the
    URL holds what a fresh build of the new configuration holds."""
    prefix, url = f"{BUCKET}/overwrite", f"s3://{BUCKET}/overwrite"
    old, new = _config(synthetic_root), replace(_config(synthetic_root), shard_size=3)
    run_build(new, url, progress=False, stage=tmp_path / "new-stage")  # the stage now holds `new`
    run_build(old, url, overwrite=True, progress=False, stage=tmp_path / "old-stage")
    assert any(name.endswith("-000002.tar") for name in _objects(s3, prefix))  # shard_size 2: three shards a scene
    for stage in ("elsewhere", "new-stage"):  # an empty staging folder, and one of `new` (stale: the URL is `old`)
        with pytest.raises(BadInputError, match=rf"{url}/build\.json: holds a build with another configuration"):
            run_build(new, url, progress=False, stage=tmp_path / stage)
    source = ["--source", "synthetic", "--root", str(synthetic_root), "--pairs-per-scene", "6", "--depth-size", "64"]
    build = ["-q", "build", *source, "--shard-size", "3", "--out", url, "--stage", str(tmp_path / "cli")]
    assert datagen_main(build) == 2
    assert _error_line(capsys).startswith(f"error: {url}/build.json: holds a build with another configuration")
    run_build(new, url, overwrite=True, progress=False, stage=tmp_path / "elsewhere")
    run_build(new, tmp_path / "fresh", progress=False)
    _same_build(_objects(s3, prefix), _local_files(tmp_path / "fresh"))


def test_a_garbage_build_file_at_the_url_is_one_line_naming_it(s3, synthetic_root, tmp_path, capsys):
    url = f"s3://{BUCKET}/garbage"
    s3.pipe_file(f"{BUCKET}/garbage/build.json", b"\x00garbage")
    source = ["--source", "synthetic", "--root", str(synthetic_root), "--pairs-per-scene", "6"]
    assert datagen_main(["-q", "build", *source, "--out", url, "--stage", str(tmp_path / "stage")]) == 2
    assert _error_line(capsys).startswith(f"error: {url}/build.json: not a build's configuration file (not JSON")
    assert _objects(s3, f"{BUCKET}/garbage") == {"build.json": b"\x00garbage"}


def _error_line(capsys) -> str:
    """The one ``error:`` line a command printed, and no traceback."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert "Traceback" not in err and len(lines) == 1, err
    return lines[0]


@pytest.fixture(params=["missing-bucket", "wrong-endpoint", "bad-credentials", "no-credentials"])
def store_problem(request, s3):
    """An object store that cannot serve: ``(the bucket or prefix URL to use, what the error must say)``."""
    import s3fs
    from moto.core.authorization import enable_iam_authentication

    problem = request.param
    with pytest.MonkeyPatch.context() as env:
        s3fs.S3FileSystem.clear_instance_cache()
        if problem == "missing-bucket":
            yield "s3://no-such-bucket/build", "no such bucket 'no-such-bucket'"
        elif problem == "wrong-endpoint":
            env.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_free_port()}")
            env.setenv("AWS_MAX_ATTEMPTS", "1")  # botocore's retries, with back-off, only slow the test down
            yield f"s3://{BUCKET}/uploaded", "cannot reach the object store"
        elif problem == "bad-credentials":
            with enable_iam_authentication():  # moto checks the keys: "testing" is not one it issued
                yield f"s3://{BUCKET}/uploaded", "access denied"
        else:
            for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE", "AWS_SESSION_TOKEN"):
                env.delenv(name, raising=False)
            env.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent")
            env.setenv("AWS_CONFIG_FILE", "/nonexistent")
            env.setenv("AWS_EC2_METADATA_DISABLED", "true")
            yield f"s3://{BUCKET}/uploaded", "no credentials for the object store"
        s3fs.S3FileSystem.clear_instance_cache()


def test_a_store_that_cannot_serve_ends_each_command_in_one_line(
    uploaded, store_problem, synthetic_root, tmp_path, capsys
):
    """A missing bucket, an endpoint nobody answers, keys the store refuses, no keys at all: botocore's
    errors are not OSError; each command ends with one line naming the URL and the problem (status 2)."""
    url, problem = store_problem
    source = ["--source", "synthetic", "--root", str(synthetic_root), "--pairs-per-scene", "6"]
    out = url.replace("/uploaded", "/refused")
    assert datagen_main(["-q", "build", *source, "--out", out, "--stage", str(tmp_path / "stage")]) == 2
    line = _error_line(capsys)
    assert line.startswith(f"error: {out}") and problem in line, line
    train = ["fit", "-c", str(CONFIG), f"--data.shards={url}", "--data.num_workers=0", "--trainer.logger=false"]
    train += [f"--trainer.default_root_dir={tmp_path / 'run'}", "--trainer.fast_dev_run=1"]
    evaluate = ["evaluate", "--shards", url, "--overlap", "none", "--out", str(tmp_path / "evaluate"), "-q"]
    for command, args in [(train_main, train), (oetr_main, evaluate), (datagen_main, ["show", url])]:
        assert command(args) == 2
        line = _error_line(capsys)
        assert line.startswith(f"error: {url}") and problem in line, line
    assert datagen_main(["stats", url, "--no-plot"]) == 2
    line = _error_line(capsys)
    assert line.startswith(f"error: {url}") and problem in line, line


def test_show_and_stats_read_a_bucket(uploaded, local_build, tmp_path, monkeypatch, capsys):
    """`datagen show` and `datagen stats` take a build folder URL, a glob URL or one shard's URL."""
    monkeypatch.chdir(tmp_path)  # a URL's pictures are drawn into the current folder
    assert datagen_main(["show", uploaded, "--n", "3"]) == 0 and (tmp_path / "show.png").stat().st_size > 1000
    one_shard = f"{uploaded}/{json.loads((local_build / 'manifest.json').read_text())['splits']['val']['shards'][0]}"
    assert datagen_main(["show", one_shard, "--n", "1", "--png", str(tmp_path / "one.png")]) == 0
    assert (tmp_path / "one.png").is_file()
    capsys.readouterr()
    assert datagen_main(["stats", uploaded]) == 0 and (tmp_path / "stats.png").is_file()
    printed = capsys.readouterr().out.splitlines()
    assert datagen_main(["stats", str(local_build), "--no-plot"]) == 0
    assert printed[:-1] == capsys.readouterr().out.splitlines()  # the same histograms ("plotted to" aside)
    assert read_records(uploaded) == read_records(local_build)
    train = [r for r in read_records(local_build) if r["split"] == "train"]
    assert read_records(f"{uploaded}/train/*.tar") == train  # the shards' own records, read through
