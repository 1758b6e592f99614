"""Fuzzing the record check and the shard readers: random and mutated records, random sample fields and
random or truncated shard bytes. Whatever comes in, no exception escapes but the documented ones, and
every sample is either yielded valid or counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datagen.build.run import BuildSettings, run_build
from oetr.data.record_checks import check_record
from oetr.data.records import PairRecord
from oetr.data.shard_samples import BadSampleError, BrokenShard, ShardSample, SkipLog, decode_sample, raw_samples
from oetr.eval.inputs import Pair, Skipped, shard_pair
from oetr.eval.pair_stream import UndecodableError

# Derandomized: the same examples every run (CI must not fail by chance); widen max_examples to search more.
FUZZ = settings(
    max_examples=150, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=6), children, max_size=5),
    max_leaves=20,
)


@pytest.fixture(scope="module")
def samples(synthetic_root, tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("fuzz")
    run_build(BuildSettings(source="synthetic", root=str(synthetic_root), pairs_per_scene=4), out, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    urls = [str(out / s) for split in manifest["splits"].values() for s in split["shards"]]
    raw = wds.WebDataset(urls, shardshuffle=False)
    return [{k: v for k, v in s.items() if k == "__key__" or not k.startswith("__")} for s in raw]


def _checked(data) -> bool:
    """Whether ``data`` (JSON-able) passes as a record; anything but ``ValueError`` escaping fails the test."""
    try:
        PairRecord.from_json(json.dumps(data))
    except ValueError:
        return False
    return True


def _path(data: dict, field: str, rng: np.random.Generator):
    """A random path ``[field, index, ...]`` into the nested lists of a record field."""
    path, target = [field], data[field]
    while isinstance(target, list) and target and rng.random() < 0.7:
        index = int(rng.integers(len(target)))
        path.append(index)
        target = target[index]
    return path


@FUZZ
@given(value=json_values, seed=st.integers(0, 2**31 - 1))
def test_mutated_records_pass_or_fail_cleanly(samples, value, seed):
    rng = np.random.default_rng(seed)
    meta = json.loads(samples[int(rng.integers(len(samples)))]["meta.json"])
    fields = sorted(meta)
    path = _path(meta, fields[int(rng.integers(len(fields)))], rng)
    target = meta
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = value
    if _checked(meta):  # a record that passes is usable: its geometry builds and its boxes are finite
        record = PairRecord.from_json(json.dumps(meta))
        assert np.isfinite(record.geometry.T_0to1.matrix).all() and np.isfinite(record.box0 + record.box1).all()


@FUZZ
@given(data=json_values)
def test_random_json_is_never_a_record_by_accident(data):
    assert not _checked(data)
    if isinstance(data, dict):
        with pytest.raises((ValueError, KeyError)):
            check_record(data)


def _evaluated(sample: dict) -> Pair | Skipped:
    """What evaluation makes of a sample: :func:`shard_pair`, its images decoded (a skip if they do not)."""
    pair = shard_pair(sample)
    if isinstance(pair, Pair):
        try:
            pair.images()
        except UndecodableError as e:
            return e.skipped
    return pair


@FUZZ
@given(fields=st.dictionaries(st.sampled_from(["meta.json", "image0.jpg", "image1.jpg", "depth0.npy", "depth1.npy"]),
                              st.binary(max_size=64), max_size=5),
       keep=st.sets(st.sampled_from(["meta.json", "image0.jpg", "image1.jpg", "depth0.npy", "depth1.npy"])),
       seed=st.integers(0, 2**31 - 1))  # fmt: skip
def test_random_sample_fields_decode_or_are_bad_samples(samples, fields, keep, seed):
    """Real fields replaced by random bytes, or dropped: a valid sample, or one BadSampleError."""
    real = samples[seed % len(samples)]
    sample = {"__key__": real["__key__"], **{k: v for k, v in real.items() if k in keep}, **fields}
    try:
        decoded = decode_sample(sample)
    except BadSampleError as e:
        assert e.reason in ("bad-record", "bad-image", "bad-depth")
        # Evaluation does not read depth: only a bad record or image skips its pair there.
        assert isinstance(_evaluated(sample), Skipped) == (e.reason != "bad-depth")
        return
    assert isinstance(decoded, ShardSample) and isinstance(_evaluated(sample), Pair)
    assert [decoded.images[0].shape[1], decoded.images[0].shape[0]] == decoded.record.size0


@FUZZ
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=8))
def test_damaged_shards_yield_valid_samples_or_counted_skips(samples, tmp_path_factory, cut, flips):
    """A real shard truncated at a random point, with random bytes overwritten: every raw sample read is
    yielded decoded or counted, a broken shard is counted once, and nothing else escapes."""
    folder = tmp_path_factory.mktemp("damaged")
    path = Path(folder) / "shard.tar"
    with wds.TarWriter(str(path), encoder=False) as writer:
        for sample in samples:
            writer.write(sample)
    data = bytearray(path.read_bytes()[: int(len(path.read_bytes()) * cut)])
    for where, byte in flips:
        if data:
            data[int(where * (len(data) - 1))] = byte
    path.write_bytes(bytes(data))
    raws = list(raw_samples([str(path)]))
    broken = [r for r in raws if isinstance(r, BrokenShard)]
    assert len(broken) <= 1 and (not broken or raws[-1] is broken[0])
    skips = SkipLog("fuzz", max_consecutive=1 << 30)
    good = 0
    for raw in raws:
        if isinstance(raw, BrokenShard):
            skips.skip("unreadable-shard", raw.message)
            continue
        try:
            decode_sample(raw)
        except BadSampleError as e:
            skips.skip(e.reason, str(e))
            continue
        good += 1
    assert good + skips.total == len(raws)
