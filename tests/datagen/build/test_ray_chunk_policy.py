"""Which scenes a Ray build cuts into chunk tasks (:class:`datagen.build.ray.ChunkPolicy`): pure arithmetic, no
Ray needed."""

from __future__ import annotations

from datagen.build.ray import ChunkPolicy


def test_one_scene_on_two_cpus_is_cut():
    assert ChunkPolicy(scenes=1, cpus=2, score_chunk=500).planned("a", 800)  # share 400


def test_as_many_equal_scenes_as_cpus_are_not_cut():
    policy = ChunkPolicy(scenes=2, cpus=2, score_chunk=500)
    assert not policy.planned("a", 800)  # share (800 + 1 x 800) / 2 = 800: not more
    assert not policy.planned("b", 800)


def test_more_scenes_than_cpus_are_not_cut_until_few_are_left():
    policy = ChunkPolicy(scenes=4, cpus=2, score_chunk=500)
    assert [policy.planned(s, 800) for s in "abc"] == [False, False, False]  # share 1600, then 1600, 1600
    for s in "abc":
        policy.written(s)
    assert policy.planned("d", 800)  # alone: share 400


def test_a_huge_scene_among_small_ones_is_cut_the_small_ones_not():
    policy = ChunkPolicy(scenes=10, cpus=8, score_chunk=500)
    small = [policy.planned(f"s{k}", 600) for k in range(9)]  # share 10 x 600 / 8 = 750 each time
    assert small == [False] * 9
    assert policy.planned("huge", 20000)  # share (5400 + 20000) / 8 = 3175


def test_a_scene_at_most_score_chunk_is_never_cut_and_a_failed_plan_counts_as_planned():
    policy = ChunkPolicy(scenes=2, cpus=64, score_chunk=500)
    assert not policy.planned("failed", None)
    assert not policy.planned("small", 500)
    assert policy.unplanned == 0
