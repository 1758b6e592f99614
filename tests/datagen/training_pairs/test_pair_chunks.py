"""A scene's pair selection cut into scoring chunks (as ``--executor ray`` spreads a huge scene over a
cluster) chooses exactly the pairs of one uncut pass, whatever the cut."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from build_processes import small_config, small_scenes

from datagen.build.ray import ScenePlan, chunk_task
from datagen.build.scene import HeldScene, load_scene
from datagen.timing import StageTimer
from datagen.training_pairs.overlap import PairScorer
from datagen.training_pairs.selection import choose_pairs, plan_pairs, score_chunk, select_pairs


def _ignore(*_):
    pass


@pytest.fixture(scope="module")
def scene_and_config(tmp_path_factory):
    config = small_config(small_scenes(tmp_path_factory.mktemp("chunks"), seed=3))
    return load_scene(config, "synth001", StageTimer()), config


def _scorer(scene, config):
    return PairScorer(scene.views, config.stride, config.depth_tolerance)


def _as_tuple(selection):
    return (
        [(p.i, p.j, p.covisible, p.overlap.overlap, *p.overlap.box0, *p.overlap.box1) for p in selection.pairs],
        selection.candidates,
        selection.candidate_method,
        selection.scored,
        selection.in_range,
        selection.skips.as_dict(),
        selection.bad_views,
    )


@pytest.mark.parametrize("size", [1, 4, 7, 1000])
def test_any_cut_into_chunks_chooses_the_same_pairs(scene_and_config, size):
    scene, config = scene_and_config
    whole = select_pairs(scene, config, _scorer(scene, config), _ignore)
    plan = plan_pairs(scene, config)
    assert len(plan) >= 12  # six views: most pairs are candidates, none pre-sampled away
    # Each chunk scored by a scorer of its own, as in separate tasks.
    chunks = [
        score_chunk(scene, plan, _scorer(scene, config), start, min(start + size, len(plan)), _ignore)
        for start in range(0, len(plan), size)
    ]
    assert _as_tuple(choose_pairs(scene.id, config, plan, chunks)) == _as_tuple(whole)
    assert whole.pairs, "the scene chose no pair: nothing was compared"


def test_chunks_that_do_not_cover_the_plan_are_refused(scene_and_config):
    scene, config = scene_and_config
    plan = plan_pairs(scene, config)
    n = len(plan)
    first, last = (score_chunk(scene, plan, _scorer(scene, config), a, b, _ignore) for a, b in [(0, 5), (6, n)])
    with pytest.raises(ValueError, match=f"do not cover its {n} pairs"):
        choose_pairs(scene.id, config, plan, [first, last])
    with pytest.raises(ValueError, match="do not cover"):
        choose_pairs(scene.id, config, plan, [last, first])


def test_plan_cuts_into_even_chunks_and_scene_plan_memory(scene_and_config):
    scene, config = scene_and_config
    planned = ScenePlan(plan_pairs(scene, config), scene)
    n = len(planned.plan)
    assert planned.plan.chunks(n) == []  # one task scores them all
    for size in range(1, n):
        cut = planned.plan.chunks(size)
        assert [a for a, _ in cut] == [0, *[b for _, b in cut[:-1]]] and cut[-1][1] == n
        lengths = [b - a for a, b in cut]
        assert len(cut) == -(-n // size) and max(lengths) <= size and max(lengths) - min(lengths) <= 1
    # A chunk reads only its pairs' views: never more than the write task, which reads them all.
    assert planned.chunk_memory(0, 1) < planned.chunk_memory(0, n) < planned.write_memory()


def test_a_chunk_whose_depth_maps_are_gone_since_the_plan_counts_them_as_skips(tmp_path):
    """A chunk task takes the scene as its plan loaded it (no reload); depth maps deleted since are counted and
    named, as in a local worker, not raised."""
    config = small_config(small_scenes(tmp_path, seed=3))  # a scene of its own: its depth maps go
    scene = load_scene(config, "synth001", StageTimer())
    planned = ScenePlan(plan_pairs(scene, config), scene)
    for view in scene.views:
        Path(view.depth_path).unlink()
    chunk, _ = chunk_task(config, "synth001", planned, 0, 4)
    assert chunk.scored == [] and chunk.skips.as_dict() == {"missing-depth": 4}
    assert chunk.bad_views and set(chunk.bad_views.values()) == {"missing-depth"}


def test_a_worker_holds_a_scene_for_its_own_plan_only(scene_and_config):
    """Ray's workers outlive a build: a held scene serves the jobs of the plan it was loaded for, and a later
    plan of the same scene and configuration (the files may have changed since) gets its own."""
    scene, config = scene_and_config
    held, later = HeldScene(), copy.deepcopy(scene)
    assert held.get(config, scene.id, StageTimer(), scene, "plan-1")[0] is scene
    assert held.get(config, scene.id, StageTimer(), later, "plan-1")[0] is scene  # the same plan: held
    assert held.get(config, scene.id, StageTimer(), later, "plan-2")[0] is later
