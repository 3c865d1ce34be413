"""Score a planned trajectory in one scene, as NAVSIM's PDM scorer does.

The plan and the PDM-Closed reference are simulated from the true ego state (LQR
tracker + kinematic bicycle, 41 states at 10 Hz) and scored together: EP is normalised
against the better of the two. v2 also applies the human-penalty filter and, given the
scene 0.5 s earlier with its plan, extended comfort.

`SceneScorer` does this for many plans of one scene without repeating what does not
depend on the plan: the references' simulation (kept in the metric cache,
`with_reference_states`), PDM-Closed's sub-scores and the human filter's row. Its rows
are bit-identical to scoring each plan alone with the references re-simulated
(tests/pdm/old_scorer.py, tests/pdm/test_exactness.py).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from base.errors import UserError
from drive.pdm.closed import PDMClosedPlan, plan_pdm_closed_versions
from drive.pdm.combine import HUMAN_FILTERED, check_version, combine
from drive.pdm.combine import human_filter as apply_human_filter
from drive.pdm.comfort import extended_comfort
from drive.pdm.inputs import N_STATE, PDM_CLOSED_VERSIONS, SIM_STEPS, SceneInputs
from drive.pdm.rollouts import normalized_with_reference, reference_part, score_rows
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.simulate import simulate
from drive.pdm.trajectory import reference_states


def ordered_row(row: dict[str, float], version: str) -> dict[str, float]:
    """The row `score_scene` returns: sub-metrics in NAVSIM's order, the score, progress."""
    keys = (
        ("nc", "dac", "ddc", "ttc", "ep", "c")
        if version == "v1"
        else ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")
    )
    out = {k: row[k] for k in keys}
    out["pdms" if version == "v1" else "epdms"] = combine(out, version)
    out["progress_m"] = row["progress_m"]
    return out


def simulate_plan(inputs: SceneInputs, trajectory: np.ndarray, interval_s: float = 0.5) -> np.ndarray:
    """The (41, 11) simulated states of a rear-axle-frame plan."""
    ref = reference_states(trajectory, interval_s, inputs.ego, inputs.time_us)
    return simulate(ref[None], inputs.ego, inputs.vehicle, simulation=inputs.simulation)[0]


def with_reference_states(inputs: SceneInputs, geometry: SceneGeometry | None = None) -> SceneInputs:
    """The scene with PDM-Closed's plan (planned if missing) and the human's plan
    simulated once and kept (`pdm_closed_states`, `human_states`), and, where PDM-Closed
    is planned here, its reference per version (`pdm_closed_reference_states`, what EP is
    normalised with): what the metric cache stores, so that no scoring simulates them
    again."""
    planned = inputs.pdm_closed_trajectory is None
    bare = replace(inputs, pdm_closed_states=None, human_states=None, pdm_closed_reference_states=None)
    scorer = SceneScorer(bare, geometry)
    return replace(
        bare,
        pdm_closed_trajectory=scorer.reference_plan(),
        pdm_closed_states=scorer.reference_states(),
        human_states=scorer.human_states() if bare.human_future is not None else None,
        pdm_closed_reference_states={v: scorer.normaliser_states(v) for v in PDM_CLOSED_VERSIONS} if planned else None,
    )


@dataclass(frozen=True)
class Rollout:
    """A plan simulated in its scene: the scene's log time and the (41, 11) states."""

    timestamp_s: float
    states: np.ndarray


class SceneScorer:
    """Scores any number of plans in one scene, as `score_scene` scores each.

    PDM-Closed's plan and the human's are simulated at most once (not at all when the
    scene holds their states, as the metric cache does); PDM-Closed's part of the EP
    normalisation and the human filter's row are computed once per version; a plan equal
    to one of the two is not simulated again.
    """

    def __init__(self, inputs: SceneInputs, geometry: SceneGeometry | None = None) -> None:
        self.inputs = inputs
        self._geometry = geometry
        self._plan: np.ndarray | None = inputs.pdm_closed_trajectory
        self._planned: dict[str, PDMClosedPlan] | None = None
        self._states: dict[str, np.ndarray] = {}
        self._reference: dict[str, tuple[float, float]] = {}
        self._human: dict[str, dict[str, float]] = {}

    @property
    def geometry(self) -> SceneGeometry:
        """The scene's map and agent geometry (built when first needed: simulating does not)."""
        if self._geometry is None:
            self._geometry = SceneGeometry.build(self.inputs)
        return self._geometry

    # ---- the two reference plans -----------------------------------------------------
    def reference_plan(self) -> np.ndarray:
        """PDM-Closed's plan: the scene's, else planned here (once; v2's rules)."""
        if self._plan is None:
            self._plan = self._pdm_closed()["v2"].trajectory
        return self._plan

    def _pdm_closed(self) -> dict[str, PDMClosedPlan]:
        if self._planned is None:
            self._planned = plan_pdm_closed_versions(self.inputs, PDM_CLOSED_VERSIONS)
        return self._planned

    def normaliser_states(self, version: str) -> np.ndarray:
        """(41, 11) states of the PDM-Closed rollout that EP is normalised with: NAVSIM's
        reference for `version` (the scene's, else planned here), or, for a scene that
        gives a PDM-Closed plan without references, that plan's."""
        refs = self.inputs.pdm_closed_reference_states
        if refs is not None and version in refs:
            return refs[version]
        if self.inputs.pdm_closed_trajectory is not None:
            return self.reference_states()
        return self._pdm_closed()[check_version(version)].states

    def reference_states(self) -> np.ndarray:
        """(41, 11) simulated states of PDM-Closed's plan."""
        if "pdm_closed" not in self._states:
            cached = self.inputs.pdm_closed_states if self.inputs.pdm_closed_trajectory is not None else None
            self._states["pdm_closed"] = (
                cached
                if cached is not None
                else simulate_plan(self.inputs, self.reference_plan(), self.inputs.plan_interval_s)
            )
        return self._states["pdm_closed"]

    def human_states(self) -> np.ndarray:
        """(41, 11) simulated states of the human's plan."""
        if "human" not in self._states:
            if self.inputs.human_future is None:
                raise UserError(f"scene {self.inputs.token}: the scene has no human_future")
            cached = self.inputs.human_states
            self._states["human"] = (
                cached
                if cached is not None
                else simulate_plan(self.inputs, self.inputs.human_future, self.inputs.plan_interval_s)
            )
        return self._states["human"]

    # ---- plans ------------------------------------------------------------------------
    def simulate(self, plans: list[np.ndarray], interval_s: float = 0.5) -> np.ndarray:
        """(P, 41, 11) simulated states of rear-axle-frame plans `interval_s` apart."""
        out = np.empty((len(plans), SIM_STEPS, N_STATE))
        todo: list[int] = []
        refs: list[np.ndarray] = []
        for i, plan in enumerate(plans):
            known = self._known_states(plan, interval_s)
            if known is not None:
                out[i] = known
            else:
                todo.append(i)
                refs.append(reference_states(plan, interval_s, self.inputs.ego, self.inputs.time_us))
        if todo:
            out[todo] = simulate(
                np.stack(refs), self.inputs.ego, self.inputs.vehicle, simulation=self.inputs.simulation
            )
        return out

    def _known_states(self, plan: np.ndarray, interval_s: float) -> np.ndarray | None:
        if interval_s != self.inputs.plan_interval_s:
            return None
        plan = np.asarray(plan)
        ref = self.inputs.pdm_closed_trajectory
        if ref is not None and plan.shape == ref.shape and np.array_equal(plan, ref):
            return self.reference_states()
        human = self.inputs.human_future
        if human is not None and plan.shape == human.shape and np.array_equal(plan, human):
            return self.human_states()
        return None

    def score(
        self,
        states: np.ndarray,
        version: str = "v1",
        *,
        previous: list[Rollout | None] | None = None,
        human_filter: bool | None = None,
    ) -> list[dict[str, float]]:
        """One `score_scene` row per plan of (P, 41, 11) simulated states.

        previous (v2): per plan, the same planner's plan in the scene 0.5 s earlier,
        simulated there (EC), or None (EC NaN). human_filter (v2): default on when the
        scene holds the human future.
        """
        return self.score_versions(states, (version,), previous=previous, human_filter=human_filter)[version]

    def score_versions(
        self,
        states: np.ndarray,
        versions: tuple[str, ...] = ("v1", "v2"),
        *,
        previous: list[Rollout | None] | None = None,
        human_filter: bool | None = None,
        ec_detail: list[dict[str, float] | None] | None = None,
    ) -> dict[str, list[dict[str, float]]]:
        """`score` for each version, the footprints and what else does not depend on the
        version computed once.  With v2, `ec_detail` (a list) receives per plan the RMS
        difference of each signal EC compares (`extended_comfort`), or None where EC is not
        scored; the rows themselves stay NAVSIM's."""
        states = np.asarray(states, dtype=np.float64)
        filters = {v: self._use_filter(check_version(v), human_filter) for v in versions}
        inputs, ref = self.inputs, self.reference_states()
        # PDM-Closed's rows (the rollout each version normalises EP with) and the human's,
        # while not known yet, are scored along with the plans (every sub-metric but C and
        # HC is per row; those are the plans' only).
        extra: list[np.ndarray] = []
        norm_row: dict[str, int] = {}
        for v in versions:
            if v not in self._reference:
                rollout = self.normaliser_states(v)
                same = [j for j, r in enumerate(extra) if r is rollout]
                norm_row[v] = same[0] if same else len(extra)
                if not same:
                    extra.append(rollout)
        human_row = None
        if any(filters[v] and v not in self._human for v in versions):
            human_row = len(extra)
            extra.append(self.human_states())
        rows_in = np.concatenate([np.stack(extra), states]) if extra else states
        k = len(extra)
        subs = score_rows(rows_in, self.geometry, versions, inputs.human_past, comfort_from=k, scored_with=ref)
        out: dict[str, list[dict[str, float]]] = {}
        for v in versions:
            sub = subs[v]
            if v in norm_row:
                self._reference[v] = reference_part(sub, norm_row[v], v)
            if human_row is not None and filters[v] and v not in self._human:
                # The human alone, without history: the filter reads its per-row scores.
                self._human[v] = {key: float(sub[key][human_row]) for key in HUMAN_FILTERED if key in sub}
            rows = normalized_with_reference({key: val[k:] for key, val in sub.items()}, self._reference[v], v)
            if v == "v2":
                for i, row in enumerate(rows):
                    row["ec"] = float("nan")
                    prev = previous[i] if previous is not None else None
                    rms = None
                    if prev is not None:
                        row["ec"], rms = extended_comfort(states[i], prev.states, inputs.timestamp_s - prev.timestamp_s)
                    if ec_detail is not None:
                        ec_detail.append(rms)
                if filters[v]:
                    rows = [apply_human_filter(row, self._human[v]) for row in rows]
            out[v] = [ordered_row(row, v) for row in rows]
        return out

    def _use_filter(self, version: str, human_filter: bool | None) -> bool:
        if version == "v1":
            return False
        use = self.inputs.human_future is not None if human_filter is None else bool(human_filter)
        if use and self.inputs.human_future is None:
            raise UserError(f"scene {self.inputs.token}: human filter requested but the scene has no human_future")
        return use


def score_scene(
    inputs: SceneInputs,
    trajectory: np.ndarray,
    version: str = "v1",
    *,
    interval_s: float = 0.5,
    previous: tuple[SceneInputs, np.ndarray] | None = None,
    human_filter: bool | None = None,
    geometry: SceneGeometry | None = None,
    previous_states: np.ndarray | None = None,
) -> dict[str, float]:
    """Every sub-metric and the scene's PDMS (v1) or EPDMS (v2).

    trajectory: (N, 3) poses in the t0 rear-axle frame, `interval_s` apart.
    previous (v2): (scene inputs 0.5 s earlier in the same log, the plan made there) for
    EC; without it EC is NaN and carries no weight. previous_states: that plan's (41, 11)
    simulated states, when the caller has them (`simulate_plan` there); then the plan is
    not simulated again.
    human_filter (v2): default on when the scene holds the human future.
    """
    check_version(version)
    scorer = SceneScorer(inputs, geometry)
    states = scorer.simulate([trajectory], interval_s)
    prev = None
    if version == "v2" and previous is not None:
        prev_inputs, prev_plan = previous
        if previous_states is None:
            previous_states = simulate_plan(prev_inputs, prev_plan, interval_s)
        prev = Rollout(prev_inputs.timestamp_s, previous_states)
    return scorer.score(states, version, previous=[prev], human_filter=human_filter)[0]
