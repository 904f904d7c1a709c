"""Time the 6-DOF closed-loop simulation against python-control's ``forced_response``.

Ours: :func:`napas_gpt.sim.loop.simulate` of the 6-axis loop (9.5 Hz, 2 kHz by default)
with the rigid-body + GP feedforward from an exported predictor file, on the twin (its
static disturbance evaluated at the actual position by the fixed point, noise, air-mount
motion) over a 10 s paper-path trajectory. The predictor is loaded once, outside the timing;
the timing covers everything else (GP over the trajectory, noise, drift, F_dist, filtering).

python-control: ``forced_response`` of the equivalent LTI loop (six per-axis closed loops
built with ``interconnect`` from the ZOH plant and the controller, ``append``-ed: 36 states,
12 inputs [s, d] per axis, 12 outputs [q, u_fb]) for the same number of samples, fed with
our exogenous signals (including our F_dist at the actual position, which it cannot compute
itself); its z error is compared with ours as a cross-check.

The two run interleaved, one of each per round; the last line is
``ratio ours/python-control: <x>``, the median of the rounds' ratios.

    python scripts/bench_sim.py                       # makes a small predictor in a temp dir
    python scripts/bench_sim.py --predictor outputs/.../predictor.pt --repeats 7
    python scripts/bench_sim.py --plant lti           # twin static effects off (pure LTI)
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import control
import numpy as np
import torch

from napas_gpt.sim.control import design_controller
from napas_gpt.sim.feedforward import load_feedforward_predictor
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.trajectory import paper_validation_waypoints, xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.testing import quick_predictor
from napas_gpt.twin.config import twin_config
from napas_gpt.twin.plant import build_twin

ROOT = Path(__file__).resolve().parents[1]


def trajectory_of(duration: float, fs: float):
    """The paper path at 30 mm/s, padded with standstill to exactly ``duration`` seconds."""
    args = (paper_validation_waypoints(), 0.03, 0.5, 10.0, 500.0, 1.0 / fs)
    probe = xy_path(*args, dwell=0.5, lead_in=0.25)
    if probe.duration > duration:
        raise SystemExit(
            f"--duration {duration} s is shorter than the path ({probe.duration:.2f} s)"
        )
    return xy_path(*args, dwell=0.5, lead_in=0.25, lead_out=duration - probe.duration)


def python_control_loop(controller, masses):
    """36-state LTI loop: per axis inputs [s, d], outputs [q, u_fb]."""
    ts = 1.0 / controller.fs
    systems = []
    for i, (axis, mass) in enumerate(zip(controller.axes, masses)):
        plant = control.ss(
            [[1.0, ts], [0.0, 1.0]],
            [[ts**2 / (2 * mass)], [ts / mass]],
            [[1.0, 0.0]],
            [[0.0]],
            ts,
            inputs="F",
            outputs="q",
            name=f"P{i}",
        )
        a, b, c, d = axis.state_space()
        feedback = control.ss(a, b, c, d, ts, inputs="e", outputs="u", name=f"K{i}")
        error = control.summing_junction(["s", "-q"], "e", name=f"E{i}", dt=ts)
        force = control.summing_junction(["u", "d"], "F", name=f"F{i}", dt=ts)
        systems.append(
            control.interconnect(
                [plant, feedback, error, force], inplist=["s", "d"], outlist=["q", "u"], dt=ts
            )
        )
    return control.append(*systems)


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictor", type=Path, default=None, help="exported predictor file")
    parser.add_argument("--duration", type=float, default=10.0, help="trajectory length [s]")
    parser.add_argument("--fs", type=float, default=2000.0, help="sample rate [Hz]")
    parser.add_argument("--bandwidth", type=float, default=9.5, help="loop bandwidth [Hz]")
    parser.add_argument("--repeats", type=int, default=9)  # interleaved rounds
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--plant", choices=("twin", "lti"), default="twin")
    # Earlier versions timed python-control separately; the option is kept so that the
    # commands in docs/benchmarks.md still run (the rounds are --repeats now).
    parser.add_argument("--pc-repeats", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    twin_cfg = twin_config()
    twin = build_twin(twin_cfg)
    controller = design_controller(args.bandwidth, args.fs)
    trajectory = trajectory_of(args.duration, args.fs)
    n = len(trajectory)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.predictor
        if path is None:
            t0 = time.perf_counter()
            path = quick_predictor(twin, Path(tmp) / "predictor.pt", adam_steps=0)
            print(f"made a small predictor {path.name} ({time.perf_counter() - t0:.1f} s)")
        t0 = time.perf_counter()
        predictor = load_feedforward_predictor(path)
        load_s = time.perf_counter() - t0
        if args.plant == "lti":
            for effect in twin.static_effects.values():
                effect.enabled = False
        plant = plant_from_twin(twin)

        def ours():
            return simulate(trajectory, controller, plant, feedforward=predictor, seed=0)

        result = ours()  # warm-up (lazy imports, allocator)

    # python-control on the same exogenous signals. It starts from the zero state, i.e. at
    # rest with the integrator empty: ours with initial_state="rest" is the same loop.
    rest = simulate(
        trajectory,
        controller,
        plant,
        feedforward=predictor,
        seed=0,
        options=LoopOptions(initial_state="rest"),
    )
    setpoint = (rest.ref - (rest.q_meas - rest.q))[0].numpy()  # s = r - n - g
    force = rest.f_ff[0].numpy().copy()  # d = u_ff + F_dist e_z - m g e_z
    force[:, 2] += rest.f_dist[0].numpy() - plant.masses[2] * plant.gravity
    reference0 = rest.ref[0, 0].numpy()
    t0 = time.perf_counter()
    loop = python_control_loop(controller, plant.masses)
    build_s = time.perf_counter() - t0
    inputs = np.empty((12, n))
    inputs[0::2] = (setpoint - reference0).T  # deviation from the start pose
    inputs[1::2] = force.T
    times = np.arange(n) / args.fs

    def theirs():
        return control.forced_response(loop, times, inputs)

    # Interleaved, one of each per round: this host's speed drifts by up to 1.5x within a
    # minute, so the ratio is the median of the rounds' ratios, not of two separate runs.
    response = theirs()  # warm-up
    rounds = max(args.repeats, 1)
    t_ours_all, t_pc_all, ratios = [], [], []
    for _ in range(rounds):
        t_a, result = median_time(ours, 1)
        t_b, response = median_time(theirs, 1)
        t_ours_all.append(t_a)
        t_pc_all.append(t_b)
        ratios.append(t_a / t_b)
    t_ours, t_pc = statistics.median(t_ours_all), statistics.median(t_pc_all)
    q_pc = response.outputs[0::2].T + reference0
    z_error_pc = rest.ref[0, :, 2].numpy() - q_pc[:, 2]
    z_error_ours = rest.true_error[0, :, 2].numpy()
    mismatch = float(np.abs(z_error_pc - z_error_ours).max() / np.abs(z_error_pc).max())

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"python-control {control.__version__}"
    )
    print(
        f"loop: 6 axes, {args.bandwidth:g} Hz at {args.fs:g} Hz; trajectory {trajectory.duration:g} s "
        f"= {n} samples; plant: {args.plant}; predictor {Path(path).name}, "
        f"{predictor.meta.get('n_inducing')} inducing points (loaded in {1e3 * load_s:.0f} ms)"
    )
    print(
        f"ours: {1e3 * t_ours:.1f} ms median of {rounds} ({result.info['method']}, "
        f"{result.info['passes']} passes, {result.info['static_evaluations']} F_dist evaluation), "
        f"{trajectory.duration / t_ours:.0f}x faster than real time"
    )
    print(
        f"python-control forced_response ({loop.nstates} states): {1e3 * t_pc:.1f} ms median of "
        f"{rounds} (+ {1e3 * build_s:.0f} ms to build the loop)"
    )
    print(f"z error ours vs python-control (rest start): max rel. difference {mismatch:.2e}")
    print(f"per-round ratios (interleaved): {', '.join(f'{r:.3f}' for r in ratios)}")
    print(f"ratio ours/python-control: {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
