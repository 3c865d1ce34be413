"""The fast scorer is bit-identical to the scorer as it was (tests/pdm/old_scorer.py).

The old path re-simulates PDM-Closed's plan (and the human's, and the previous frame's)
on every `score_scene` call, steps the tracker and bicycle as batched numpy calls, and
queries the map and the agents with STRtree predicates. The new path takes the
references' states from the metric cache, steps each rollout on floats, tests prepared
polygons after a bounding-box filter and scores many plans of a scene together. Every
float of every row must be the same bits, on the eval fixture's world (the one
tests/eval/conftest.py builds) and on crafted scenes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drive.pdm import SceneGeometry, SceneInputError, SceneInputs, constant_velocity, pdm_closed, score_scene
from drive.pdm.comfort import extended_comfort
from drive.pdm.crafted import LANE_WIDTH, AgentSpec, _rect, straight_road
from drive.pdm.inputs import SIM_DT_S, EgoState, VehicleParams
from drive.pdm.scorer import SceneScorer, simulate_plan, with_reference_states
from drive.pdm.simulate import simulate
from drive.pdm.trajectory import reference_states
from drive.report.metrics import flat_row
from drive.report.score import RolloutCache, link_previous, score_scene_methods
from tests.pdm import old_scorer as old

T = 0.5 * np.arange(1, 9)


def _bits(row: dict[str, float]) -> tuple[tuple[str, ...], bytes]:
    return tuple(row), np.array(list(row.values()), dtype=np.float64).tobytes()


def assert_same_row(new: dict[str, float], ref: dict[str, float], what: str) -> None:
    assert _bits(new) == _bits(ref), f"{what}:\n new {new}\n old {ref}"


def _bare(inputs: SceneInputs) -> SceneInputs:
    return replace(inputs, pdm_closed_states=None, human_states=None)


def _plans(inputs: SceneInputs, rng: np.random.Generator, few: bool = False) -> list[tuple[str, np.ndarray, float]]:
    """(name, plan, interval) of what a scene is scored with: baselines, noisy plans, a
    stop, a swerve off the road, a plan at 0.1 s (`few`: the first five)."""
    human = inputs.human_future
    speed = max(float(np.hypot(inputs.ego.vx, inputs.ego.vy)), 1.0)
    plans = [
        ("cv", constant_velocity(inputs), 0.5),
        ("human", human, 0.5),
        ("pdm_closed", inputs.pdm_closed_trajectory, 0.5),
        ("stop", np.zeros((8, 3)), 0.5),
        ("swerve", np.stack([speed * T, 0.4 * T**2, 0.15 * T], 1), 0.5),
    ]
    for i in range(2):
        plans.append((f"noisy{i}", human + rng.normal(scale=[1.0, 0.6, 0.08], size=human.shape), 0.5))
    fine_t = 0.1 * np.arange(1, 41)
    plans.append(("fine", np.stack([speed * fine_t, 0.02 * fine_t**2, 0.01 * fine_t], 1), 0.1))
    return [plans[i] for i in (0, 1, 2, 4, 5)] if few else plans


def _compare_scene(
    inputs: SceneInputs, previous: SceneInputs | None, rng: np.random.Generator, few: bool = False
) -> int:
    """Every plan, both versions (v2 with the filter on and off), with EC against the
    previous frame when there is one: the new score_scene (states cached or not) against
    the old."""
    geo, old_geo = SceneGeometry.build(inputs), old.StepwiseGeometry.of(inputs)
    bare = _bare(inputs)
    prev_plans = {name: (plan, dt) for name, plan, dt in _plans(previous, np.random.default_rng(7))} if previous else {}
    n = 0
    variants = (("v1", None), ("v2", None)) if few else (("v1", None), ("v2", None), ("v2", False))
    for name, plan, dt in _plans(inputs, rng, few):
        prev = (previous, prev_plans[name][0]) if name in prev_plans and prev_plans[name][1] == dt else None
        for version, filt in variants:
            ref = old.score_scene(
                inputs, plan, version, interval_s=dt, previous=prev, human_filter=filt, geometry=old_geo
            )
            what = f"{inputs.token} {name} {version} filter={filt}"
            assert_same_row(
                score_scene(inputs, plan, version, interval_s=dt, previous=prev, human_filter=filt, geometry=geo),
                ref,
                what,
            )
            if filt is None:
                assert_same_row(
                    score_scene(bare, plan, version, interval_s=dt, previous=prev, human_filter=filt),
                    ref,
                    what + " (no cached states)",
                )
            if prev is not None and version == "v2" and filt is None:
                states = simulate_plan(prev[0], prev[1], dt)
                assert_same_row(
                    score_scene(
                        inputs,
                        plan,
                        version,
                        interval_s=dt,
                        previous=prev,
                        human_filter=filt,
                        geometry=geo,
                        previous_states=states,
                    ),
                    ref,
                    what + " (previous states)",
                )
            n += 1
    return n


# ------------------------------------------------------------------------ the eval fixture


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> list[tuple[SceneInputs, SceneInputs | None]]:
    """The eval fixture's scenes (2 logs x 7.5 s, seed 0), each with its previous frame."""
    from drive.logs.logset import find_logs
    from drive.pdm.metric_cache import MetricCache, MetricCacheConfig, build_metric_cache
    from drive.world.writer import generate

    root = tmp_path_factory.mktemp("world")
    generate(root / "logs", logs=2, seconds=7.5, seed=0)
    build_metric_cache(
        find_logs(root / "logs"),
        root / "metric",
        root / "metric-parts",
        MetricCacheConfig(splits=("train", "val", "test")),
        echo=lambda msg: None,
    )
    cache = MetricCache(root / "metric")
    linked = link_previous([(t, cache.entry(t)["log"], cache.entry(t)["timestamp_ns"] / 1e9) for t in cache.tokens])
    loaded = {s.token: cache.load(s.token) for s in linked}
    return [(loaded[s.token], loaded[s.previous] if s.previous else None) for s in linked]


def test_world_scores_are_bit_identical(world):
    rng = np.random.default_rng(0)
    assert len(world) == 8 and sum(prev is not None for _, prev in world) >= 4
    assert sum(_compare_scene(inputs, prev, rng) for inputs, prev in world) == 8 * 8 * 3


def test_world_reference_plans_and_states_are_the_old_ones(world):
    for inputs, _ in world:
        bare = replace(_bare(inputs), pdm_closed_trajectory=None)
        np.testing.assert_array_equal(pdm_closed(bare), old.pdm_closed(bare))
        np.testing.assert_array_equal(inputs.pdm_closed_trajectory, old.pdm_closed(bare))
        np.testing.assert_array_equal(
            inputs.pdm_closed_states, old.simulate_plan(inputs, inputs.pdm_closed_trajectory, inputs.plan_interval_s)
        )
        np.testing.assert_array_equal(
            inputs.human_states, old.simulate_plan(inputs, inputs.human_future, inputs.plan_interval_s)
        )


def _old_ec_signals(inputs: SceneInputs, plan: np.ndarray, previous) -> dict[str, float] | None:
    """EC's signal differences the old way: both plans simulated alone."""
    if previous is None:
        return None
    prev_inputs, prev_plan = previous
    _, rms = extended_comfort(
        old.simulate_plan(inputs, plan),
        old.simulate_plan(prev_inputs, prev_plan),
        inputs.timestamp_s - prev_inputs.timestamp_s,
    )
    return rms


def test_world_report_rows_are_the_old_loop(world):
    # drive/report/score.py scores every method of a scene together and hands the
    # simulated plans on to the next frame's EC; the old report called the old
    # score_scene twice per method, re-simulating everything.
    rng = np.random.default_rng(1)
    rollouts = RolloutCache(keep=2)
    plans_of: dict[str, dict] = {}
    for inputs, prev in world:
        plans = {
            ("constant_velocity", None): constant_velocity(inputs),
            ("human", None): inputs.human_future,
            ("pdm_closed", None): inputs.pdm_closed_trajectory,
        }
        for k in (0, 2):
            plans[("brainwam", k)] = inputs.human_future + rng.normal(scale=0.5, size=(8, 3))
        plans_of[inputs.token] = plans
        prev_plans = plans_of[prev.token] if prev is not None else None
        new = score_scene_methods(inputs, plans, previous=prev, previous_plans=prev_plans, rollouts=rollouts)
        again = score_scene_methods(inputs, plans, previous=prev, previous_plans=prev_plans)  # nothing kept
        geo = old.StepwiseGeometry.of(inputs)
        for method, plan in plans.items():
            p = (prev, prev_plans[method]) if prev is not None else None
            ref = flat_row(
                old.score_scene(inputs, plan, "v1", geometry=geo),
                old.score_scene(inputs, plan, "v2", geometry=geo, previous=p, human_filter=True),
                _old_ec_signals(inputs, plan, p),
            )
            assert_same_row(new[method], ref, f"{inputs.token} {method}")
            assert_same_row(again[method], ref, f"{inputs.token} {method} (no rollouts)")


# ------------------------------------------------------------------------- crafted scenes


def _crafted() -> list[tuple[SceneInputs, SceneInputs | None]]:
    rng = np.random.default_rng(5)
    scenes = []
    for i in range(2):  # the benchmark's kind: random cars and cones, a junction, red lights
        specs = [
            AgentSpec(
                f"a{a}",
                float(rng.uniform(-20, 120)),
                3.5 * int(rng.integers(0, 2)),
                np.pi * int(rng.integers(0, 2)),
                float(rng.uniform(0, 12)),
                "vehicle" if rng.random() < 0.7 else "traffic_cone",
            )
            for a in range(8)
        ]
        scenes.append(
            straight_road(
                ego_speed=float(rng.uniform(3, 14)),
                agents=specs,
                intersection_x=40.0,
                red_from_step=15 if i % 2 else None,
                token=f"random{i}",
            )
        )
    road_edge = straight_road(token="edge")
    road_edge = replace(
        road_edge,
        map=replace(
            road_edge.map,
            drivable_areas=type(road_edge.map.drivable_areas)(
                ("road",), (_rect(-60.0, 200.0, -VehicleParams().width / 2, 1.5 * LANE_WIDTH),)
            ),
        ),
    )
    scenes += [
        straight_road(ego_speed=0.0, agents=[AgentSpec("car", -10.0, 0.0, speed=10.0)], token="at_rest"),
        straight_road(ego_speed=0.15, agents=[AgentSpec("ped", 8.0, 0.5, category="pedestrian")], token="creeping"),
        straight_road(ego_speed=5.0, agents=[AgentSpec("car", -20.0, 0.0, speed=15.0)], token="rear"),
        straight_road(agents=[AgentSpec("car", 1.461, 2.0, speed=10.0)], intersection_x=-30.0, token="alongside"),
        straight_road(agents=[AgentSpec("car", 60.0, 0.0)], agent_steps=51, token="long_obs"),
        straight_road(ego_y=LANE_WIDTH / 2, with_history=False, token="lane_edge"),
        road_edge,
    ]
    out = []
    for sc in scenes:
        prev = replace(sc, token=f"{sc.token}-prev", timestamp_s=sc.timestamp_s - 0.5)
        out.append((with_reference_states(sc), with_reference_states(prev)))
    return out


def test_crafted_scores_are_bit_identical():
    rng = np.random.default_rng(2)
    for inputs, prev in _crafted():
        _compare_scene(inputs, prev, rng, few=not inputs.token.startswith("random"))
        np.testing.assert_array_equal(inputs.pdm_closed_trajectory, old.pdm_closed(_bare(inputs)))


# ------------------------------------------------------------------------------ simulate


def test_simulation_is_bit_identical_and_row_independent():
    rng = np.random.default_rng(3)
    for _ in range(6):
        ego_state = dict(
            x=rng.normal(scale=50),
            y=rng.normal(scale=50),
            heading=float(rng.uniform(-np.pi, np.pi)),
            vx=float(rng.choice([0.0, 0.1, rng.uniform(0, 20)])),
            ax=float(rng.normal()),
            steering_angle=float(rng.normal(scale=0.2)),
            yaw_rate=float(rng.normal(scale=0.2)),
        )
        ego = EgoState(**ego_state)
        plans = [np.cumsum(rng.normal(scale=[3.0, 1.0, 0.4], size=(8, 3)), axis=0) for _ in range(5)]
        plans += [np.zeros((8, 3)), np.array([[1.0, 0.0, 3.0]]), np.stack([20 * T, 15 * T, 3.0 * T], 1)]
        refs = np.stack([reference_states(p, 0.5, ego) for p in plans])
        new = simulate(refs, ego, VehicleParams())
        np.testing.assert_array_equal(new.view(np.int64), old.simulate(refs, ego, VehicleParams()).view(np.int64))
        for i in range(len(plans)):
            np.testing.assert_array_equal(simulate(refs[i : i + 1], ego, VehicleParams())[0], new[i])
    assert SIM_DT_S == 0.1


# ---------------------------------------------------------------------------- the fields


def test_cached_states_must_fit_their_plan_and_ego():
    sc = with_reference_states(straight_road())
    assert sc.pdm_closed_states.shape == sc.human_states.shape == (41, 11)
    with pytest.raises(SceneInputError, match="pdm_closed_states: given without pdm_closed_trajectory"):
        replace(sc, pdm_closed_trajectory=None)
    with pytest.raises(SceneInputError, match="human_states: the first state is not the ego state"):
        replace(sc, ego=replace(sc.ego, vx=sc.ego.vx + 1.0), pdm_closed_states=None)
    with pytest.raises(SceneInputError, match="pdm_closed_states: expected shape 41x11"):
        replace(sc, pdm_closed_states=sc.pdm_closed_states[:40])
    assert sc.with_pdm_closed(sc.human_future).pdm_closed_states is None  # a new plan drops the old states
    back = SceneInputs.from_arrays(*sc.to_arrays())
    np.testing.assert_array_equal(back.pdm_closed_states, sc.pdm_closed_states)
    np.testing.assert_array_equal(back.human_states, sc.human_states)


def test_a_plan_equal_to_a_reference_is_not_simulated_again():
    sc = with_reference_states(straight_road(agents=[AgentSpec("car", 40.0, 0.0)]))
    scorer = SceneScorer(sc)
    states = scorer.simulate([sc.pdm_closed_trajectory, sc.human_future, sc.human_future + 0.0])
    assert states[0].tobytes() == sc.pdm_closed_states.tobytes() and states[1].tobytes() == sc.human_states.tobytes()
    assert scorer.simulate([sc.human_future], interval_s=0.25)[0].tobytes() != sc.human_states.tobytes()
