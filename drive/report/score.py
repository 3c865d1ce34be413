"""Score every method's plan on every scene, v1 (PDMS) and v2 (EPDMS), with EC pairing.

A method is a (name, video_steps) pair: ("brainwam", 2), ("constant_velocity", None), ...
Besides the model's plans and the reference planners computed here from the metric cache
(`BASELINES`), a caller may hand in other planners' plans by name, e.g. the ego-status
MLP's (`EGO_MLP`), scored the same way with video_steps None.
EC (v2) compares a plan with the same method's plan for the scene 0.5 s earlier in the
same log, when that scene is evaluated too.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drive.report.metrics import flat_row

Method = tuple[str, int | None]
BASELINES: tuple[str, ...] = ("constant_velocity", "human", "pdm_closed")
# NAVSIM's learned blind baseline (stages/train_ego_mlp.py); its plans come from the caller.
EGO_MLP = "ego_status_mlp"
# Scenes of one log closer than this are consecutive frames (NAVSIM pairs frames 0.5 s apart).
EC_MAX_GAP_S = 0.55


def method_label(method: Method) -> str:
    name, k = method
    return name if k is None else f"{name}@{k}"


@dataclass(frozen=True)
class EvalScene:
    token: str
    log: str
    timestamp_s: float
    previous: str | None = None  # token of the frame 0.5 s earlier in the same log


def link_previous(entries: list[tuple[str, str, float]]) -> list[EvalScene]:
    """(token, log, time) -> scenes sorted by (log, time), each linked to its predecessor."""
    ordered = sorted(entries, key=lambda e: (e[1], e[2], e[0]))
    out: list[EvalScene] = []
    for i, (token, log, t) in enumerate(ordered):
        prev = None
        if i > 0:
            p_token, p_log, p_t = ordered[i - 1]
            if p_log == log and 0.0 < t - p_t < EC_MAX_GAP_S:
                prev = p_token
        out.append(EvalScene(token, log, float(t), prev))
    return out


def baseline_plans(inputs) -> dict[Method, np.ndarray]:
    """The reference planners on one scene: constant velocity, the logged human, PDM-Closed."""
    from drive.pdm import constant_velocity, pdm_closed

    plans: dict[Method, np.ndarray] = {("constant_velocity", None): np.asarray(constant_velocity(inputs), float)}
    if inputs.human_future is not None:
        plans[("human", None)] = np.asarray(inputs.human_future, float)
    ref = inputs.pdm_closed_trajectory if inputs.pdm_closed_trajectory is not None else pdm_closed(inputs)
    plans[("pdm_closed", None)] = np.asarray(ref, float)
    return plans


class RolloutCache:
    """The simulated plans of the scenes scored last, by (scene token, method).

    EC compares a plan with the same method's plan 0.5 s earlier; when that frame was
    scored here just before, its plans' states are taken from here instead of being
    simulated again. Only the `keep` latest scenes are held; an entry is used only for
    the very plan it was made from.
    """

    def __init__(self, keep: int = 64) -> None:
        self.keep = keep
        self._scenes: OrderedDict[str, dict[Method, tuple[np.ndarray, np.ndarray]]] = OrderedDict()

    def put(self, token: str, method: Method, plan: np.ndarray, states: np.ndarray) -> None:
        self._scenes.setdefault(token, {})[method] = (np.array(plan, dtype=np.float64), states)
        self._scenes.move_to_end(token)
        while len(self._scenes) > self.keep:
            self._scenes.popitem(last=False)

    def get(self, token: str, method: Method, plan: np.ndarray) -> np.ndarray | None:
        entry = self._scenes.get(token, {}).get(method)
        if entry is None or entry[0].shape != np.shape(plan) or not np.array_equal(entry[0], plan):
            return None
        return entry[1]


def score_scene_methods(
    inputs,
    plans: dict[Method, np.ndarray],
    *,
    previous=None,
    previous_plans: dict[Method, np.ndarray] | None = None,
    human_filter: bool = True,
    rollouts: RolloutCache | None = None,
) -> dict[Method, dict[str, float]]:
    """Flat v1+v2 rows of every method's plan on one scene, each as `score_scene` gives it.

    The plans are simulated together once (a plan equal to PDM-Closed's or the human's
    takes the metric cache's states) and scored for both versions with one map/agent
    geometry. `rollouts`, kept by the caller from scene to scene, supplies the previous
    frame's simulated plans for EC and receives this scene's.
    """
    from drive.pdm.scorer import Rollout, SceneScorer

    scorer = SceneScorer(inputs)
    methods = list(plans)
    states = scorer.simulate([plans[m] for m in methods])
    if rollouts is not None:
        for m, s in zip(methods, states):
            rollouts.put(inputs.token, m, plans[m], s)
    prev: list = [None] * len(methods)
    if previous is not None and previous_plans is not None:
        wanted = [i for i, m in enumerate(methods) if m in previous_plans]
        known = {
            i: rollouts.get(previous.token, methods[i], previous_plans[methods[i]]) if rollouts else None
            for i in wanted
        }
        missing = [i for i in wanted if known[i] is None]
        if missing:
            simulated = SceneScorer(previous).simulate([previous_plans[methods[i]] for i in missing])
            known.update(zip(missing, simulated))
        for i in wanted:
            prev[i] = Rollout(previous.timestamp_s, known[i])
    use_filter = bool(human_filter) and inputs.human_future is not None
    ec: list = []
    rows = scorer.score_versions(states, ("v1", "v2"), previous=prev, human_filter=use_filter, ec_detail=ec)
    return {m: flat_row(rows["v1"][i], rows["v2"][i], ec[i]) for i, m in enumerate(methods)}


def score_scenes(
    metric,
    scenes: list[EvalScene],
    plans: np.ndarray,
    ks: list[int],
    methods: list[Method],
    positions: list[int],
    human_filter: bool,
    on_progress: Callable[[int, int], None] | None = None,
    other_plans: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Scores [N, M, S] of the scenes at `positions` (zeros elsewhere, NaN where a method
    has no plan): the model's plans [N, K, 8, 3] for each k in `ks`, the plans [N, 8, 3]
    of each planner in `other_plans` (method (name, None)) and the baselines, from the
    metric cache's inputs. `on_progress(done, len(positions))` is called before the first
    scene and after each one (the caller throttles what it writes)."""
    from drive.report.metrics import SCORE_KEYS

    index = {s.token: i for i, s in enumerate(scenes)}
    rollouts = RolloutCache()  # EC reuses the previous frame's simulated plans
    out = np.zeros((len(scenes), len(methods), len(SCORE_KEYS)))
    loaded: dict[str, object] = {}
    report = on_progress or (lambda done, total: None)
    others = dict(other_plans or {})
    for name, given in others.items():
        if name in BASELINES or name == "brainwam":
            raise ValueError(f"score_scenes: {name!r} is planned here, not handed in")
        if np.shape(given)[:1] != (len(scenes),):
            raise ValueError(f"score_scenes: plans of {name!r} have shape {np.shape(given)}, want [{len(scenes)}, ...]")

    def inputs_of(token: str):
        if token not in loaded:
            loaded[token] = metric.load(token)
        return loaded[token]

    def plans_of(token: str):
        i = index[token]
        own = {("brainwam", k): plans[i, j] for j, k in enumerate(ks)}
        own.update({(name, None): given[i] for name, given in others.items()})
        return {**own, **baseline_plans(inputs_of(token))}

    report(0, len(positions))
    for done, i in enumerate(positions, 1):
        s = scenes[i]
        rows = score_scene_methods(
            inputs_of(s.token),
            plans_of(s.token),
            previous=inputs_of(s.previous) if s.previous else None,
            previous_plans=plans_of(s.previous) if s.previous else None,
            human_filter=human_filter,
            rollouts=rollouts,
        )
        for m, method in enumerate(methods):
            out[i, m] = [rows[method][k] for k in SCORE_KEYS] if method in rows else np.nan
        report(done, len(positions))
    return out
