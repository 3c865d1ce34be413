"""Our simulator against NAVSIM's own, run unmodified, on random plans.

Needs NAVSIM's and nuPlan's source on the path (neither is on PyPI), for example:

    git clone https://github.com/autonomousvision/navsim /tmp/navsim
    git clone https://github.com/motional/nuplan-devkit /tmp/nuplan
    PYTHONPATH=/tmp/navsim:/tmp/nuplan python -m ops.navsim_check.simulation --plans 1000

with the few packages their imports pull in (pyquaternion, rasterio, aioboto3, ...).
It prints how many plans differ from NAVSIM's simulated states by more than 1e-9 and
the largest difference per state field. `--write-golden PATH` also writes NAVSIM's
states for a handful of crafted plans, the vectors tests/pdm/test_navsim_simulation.py
checks in CI, where NAVSIM cannot be installed.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from drive.logs.vehicle import VehicleParams
from drive.pdm.inputs import STATE_FIELDS, EgoState
from drive.pdm.simulate import simulate
from drive.pdm.trajectory import reference_states

VEHICLE = VehicleParams()
T8 = 0.5 * np.arange(1, 9)


def navsim_states(plan: np.ndarray, interval_s: float, ego: EgoState, t0_us: int) -> np.ndarray:
    """NAVSIM's `pdm_score` path for one plan: transform, interpolate, simulate."""
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import get_trajectory_as_array, transform_trajectory
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.common.actor_state.ego_state import EgoState as NuplanEgo
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import VehicleParameters
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    vehicle = VehicleParameters(
        width=VEHICLE.width,
        front_length=VEHICLE.rear_axle_to_front,
        rear_length=VEHICLE.rear_axle_to_rear,
        cog_position_from_rear_axle=0.0,
        wheel_base=VEHICLE.wheelbase,
        vehicle_name="pacifica",
        vehicle_type="gen1",
        height=VEHICLE.height,
    )
    start = NuplanEgo.build_from_rear_axle(
        StateSE2(ego.x, ego.y, ego.heading),
        tire_steering_angle=0.0,
        vehicle_parameters=vehicle,
        time_point=TimePoint(t0_us),
        rear_axle_velocity_2d=StateVector2D(ego.vx, ego.vy),
        rear_axle_acceleration_2d=StateVector2D(ego.ax, ego.ay),
    )
    sampling = TrajectorySampling(num_poses=len(plan), interval_length=interval_s)
    interpolated = transform_trajectory(Trajectory(np.asarray(plan), sampling), start)
    future = TrajectorySampling(num_poses=40, interval_length=0.1)
    states = get_trajectory_as_array(interpolated, future, start.time_point)
    return PDMSimulator(future).simulate_proposals(states[None], start)[0]


def our_states(plan: np.ndarray, interval_s: float, ego: EgoState, t0_us: int) -> np.ndarray:
    ref = reference_states(plan, interval_s, ego, t0_us)
    return simulate(ref[None], ego, VEHICLE)[0]


def random_case(rng: np.random.Generator) -> tuple[np.ndarray, EgoState, int]:
    """A plan (8 poses at 0.5 s), a start (NAVSIM's: no steering, no yaw rate), a t0."""
    kind = int(rng.integers(7))
    v0 = rng.uniform(0, 15) if kind != 4 else rng.uniform(0, 0.3)
    speed = max(0.0, v0 + rng.normal(0, 2))
    heading = rng.normal(0, 0.05) * speed * T8 if kind in (1, 2) else np.zeros(8)
    if kind == 2:  # s-curve
        heading = 0.3 * np.sin(T8 * rng.uniform(0.5, 1.5))
    plan = np.stack([np.cumsum(speed * 0.5 * np.cos(heading)), np.cumsum(speed * 0.5 * np.sin(heading)), heading], 1)
    if kind == 3:  # noisy
        plan = plan + rng.normal(0, 0.3, plan.shape)
    if kind == 4:  # standing still, jittering
        plan = rng.normal(0, 0.01, (8, 3))
    h0 = rng.uniform(-np.pi, np.pi)
    if kind == 5:  # a stop planned while moving
        plan, v0 = np.zeros((8, 3)), rng.uniform(2, 15)
    if kind == 6:  # an s-curve through the heading wrap at +-pi
        h0 = np.pi - rng.uniform(0, 0.05)
        plan[:, 2] = 0.6 * np.sin(T8 * 1.3)
        plan[:, 1] = np.cumsum(speed * 0.5 * np.sin(plan[:, 2]))
    ego = EgoState(
        float(rng.uniform(-500, 500)),
        float(rng.uniform(-500, 500)),
        float(h0),
        float(v0),
        float(rng.normal(0, 0.1)),
        float(rng.normal(0, 1)),
        float(rng.normal(0, 0.3)),
    )
    big = rng.random() < 0.8  # log timestamps (~1.6e15 us) or small ones
    t0_us = int(rng.integers(1_600_000_000_000_000, 1_700_000_000_000_000) if big else rng.integers(0, 10**8))
    return plan, ego, t0_us


def fine(plan: np.ndarray) -> np.ndarray:
    """The same path as 40 poses at 0.1 s (as PDM-Closed's proposals are)."""
    t = 0.1 * np.arange(1, 41)
    return np.stack([np.interp(t, T8, plan[:, k]) for k in range(3)], 1)


def compare(plans: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    worst, bad = np.zeros(len(STATE_FIELDS)), 0
    for i in range(plans):
        plan, ego, t0_us = random_case(rng)
        plan, interval = (fine(plan), 0.1) if i % 4 == 3 else (plan, 0.5)
        diff = np.abs(navsim_states(plan, interval, ego, t0_us) - our_states(plan, interval, ego, t0_us)).max(0)
        worst = np.maximum(worst, diff)
        bad += bool(diff.max() > 1e-9)
    print(f"{bad} of {plans} plans differ from NAVSIM's simulated states by more than 1e-9")
    for name, value in zip(STATE_FIELDS, worst):
        print(f"  {name:18s} {value:.2e}")


GOLDEN_CASES = {
    # name: (plan, interval, ego, t0_us); t0 1700000000050000 us puts step 1 at 99999 us.
    "straight": (
        np.stack([8.0 * T8, 0 * T8, 0 * T8], 1),
        0.5,
        EgoState(10.0, -4.0, 0.3, 7.5, ax=0.4),
        1700000000050000,
    ),
    "curve": (
        np.stack([6 * np.sin(0.12 * T8) / 0.12, 6 * (1 - np.cos(0.12 * T8)) / 0.12, 0.12 * T8], 1),
        0.5,
        EgoState(-3.0, 2.0, -2.9, 6.0),
        1617000000123456,
    ),
    "s_curve": (
        np.stack([5 * T8, 1.5 * np.sin(0.9 * T8), 1.35 * np.cos(0.9 * T8) / 5], 1),
        0.5,
        EgoState(0.0, 0.0, 3.1, 5.0, vy=0.05),
        1600000000000000,
    ),
    "stop_while_moving": (np.zeros((8, 3)), 0.5, EgoState(1.0, 1.0, 1.0, 9.0, ax=-0.5), 1650000000100000),
    "noisy": (
        np.stack([4 * T8 + 0.3 * np.sin(7 * T8), 0.4 * np.cos(5 * T8), 0.1 * np.sin(3 * T8)], 1),
        0.5,
        EgoState(50.0, -20.0, 0.0, 4.0, ay=0.2),
        123456789,
    ),
    "fine_turn": (None, 0.1, EgoState(5.0, 5.0, -1.0, 3.0), 1690000000000000),
}


def golden() -> dict:
    out = {}
    for name, (plan, interval, ego, t0_us) in GOLDEN_CASES.items():
        if plan is None:
            plan = fine(np.stack([3 * T8, 0.15 * T8**2, 0.1 * T8], 1))
        out[name] = {
            "plan": np.asarray(plan).tolist(),
            "interval_s": interval,
            "ego": ego.to_array().tolist(),
            "t0_us": t0_us,
            "navsim_states": navsim_states(plan, interval, ego, t0_us).tolist(),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-golden", metavar="PATH")
    args = parser.parse_args()
    compare(args.plans, args.seed)
    if args.write_golden:
        with open(args.write_golden, "w") as f:
            json.dump(golden(), f, indent=1)
        print(f"wrote {args.write_golden}")


if __name__ == "__main__":
    main()
