"""``compdesign simulate``: the time-domain virtual experiment of the sampled-data loop."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from compdesign.cli.common import (
    RAW,
    add_compensator_args,
    add_problem_args,
    axis_name,
    compensator_from_args,
    load_from_args,
    seed,
)

if TYPE_CHECKING:
    from compdesign.measure.simulate import DigitalController, Sensors
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem
    from compdesign.optimize.stored import StoredDesign


def add_sensor_args(p: argparse.ArgumentParser) -> None:
    """``--noise`` and the sensor flags that override its preset; ``--float64``; ``--seed``."""
    p.add_argument(
        "--noise",
        choices=("default", "off"),
        default="default",
        help="sensor preset: default = 16-bit position over 0.2 m, 0.02 N rms force noise, no sensor "
        "delay; off = ideal sensors (default: default)",
    )
    p.add_argument("--position-bits", type=int, metavar="BITS", help="position quantisation [bits] (0: none)")
    p.add_argument("--position-range", type=float, metavar="M", help="position sensor range [m] (sets the quantum)")
    p.add_argument("--force-noise", type=float, metavar="N", help="force-sensor noise, rms [N]")
    p.add_argument("--sensor-delay", type=int, metavar="SAMPLES", help="sensor delay [whole samples]")
    p.add_argument(
        "--float64",
        action="store_true",
        help="run the compensator and PI stages in float64 instead of float32 (for comparison)",
    )
    p.add_argument("--seed", type=seed, default=0, help="seed of every noise stream, 0 to 2**32-1 (default 0)")


def sensors_from_args(args: argparse.Namespace) -> Sensors:
    from dataclasses import replace

    from compdesign.measure.simulate import Sensors

    sensors = Sensors.preset(args.noise)
    changes = {
        k: v
        for k, v in (
            ("position_bits", args.position_bits),
            ("position_range_m", args.position_range),
            ("force_noise_n", args.force_noise),
            ("delay_samples", args.sensor_delay),
        )
        if v is not None
    }
    return replace(sensors, **changes) if changes else sensors


def controller_from_args(
    args: argparse.Namespace, problem: Problem
) -> tuple[DigitalController, Compensator | None, StoredDesign | None]:
    """The digital part: the exported realisation of ``--design``, else the compensator flags."""
    from compdesign.measure.simulate import controller_for

    design = None
    comp: Compensator | None
    if getattr(args, "design", None):
        from compdesign.optimize.stored import read_design_file

        if args.gain is not None or args.zeros or args.poles:
            from compdesign.errors import CompdesignError

            raise CompdesignError("--gain/--zeros/--poles and --design: give one compensator")
        design = read_design_file(args.design, args.arch)
        comp = design.compensator
    else:
        comp, _ = compensator_from_args(args, problem)
    precision = "float64" if args.float64 else "float32"
    return controller_for(problem, args.arch, comp, design, precision), comp, design


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="time-domain virtual experiment of the sampled-data loop; one Parquet log per trial",
        description="Simulate the sampled-data haptic loop at its own rate: the continuous plant (manipulator, "
        "human, actuator lag, transport delay, force gain) integrated exactly between samples by the "
        "matrix exponential, the human's voluntary motion resolved finer than T, and once per sample "
        "the sensors, the environment F_d = Ze*x, the compensator and (closed) the PI force loop, as "
        "the exported float32 DF2T stages. Writes OUT/trial-NNN.parquet (columns t_s, x_m_m, x_h_m, "
        "f_h_n, f_d_n, u_n, x_hv_m, inject; README 'Log schema') and OUT/simulation.json. A run "
        "that diverges stops early (exit 3).",
        epilog="examples:\n"
        "  compdesign simulate --axis phi --arch closed --design results/phi-closed.json "
        "--excitation human-noise --duration 60 --trials 4 --seed 1 --out logs/phi-closed/\n"
        "  compdesign simulate --axis phi --arch open --compensator reference --excitation sine:2.5 --noise off",
        formatter_class=RAW,
    )
    add_problem_args(p)
    add_compensator_args(p, design=True)
    p.add_argument(
        "--excitation",
        default="human-noise",
        metavar="KIND",
        help="human-noise (band-limited random voluntary motion, default) | loop-noise (band-limited "
        "white noise at the loop break point B) | sine:F_HZ (sinusoid at B) | human-sine:F_HZ "
        "(sinusoidal voluntary motion) | force-square (±2 N, 0.5 Hz force reference, Table 3-1)",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        metavar="A",
        help="rms of the noises / peak of the sines [m] (default 0.005), peak force of force-square [N] (default 2)",
    )
    p.add_argument(
        "--bandwidth",
        type=float,
        metavar="HZ",
        help="corner of the noises' 4th-order Butterworth low-pass [Hz] (default 10 human, 200 loop)",
    )
    p.add_argument(
        "--motion",
        type=float,
        metavar="M",
        help="random voluntary motion [m rms, 10 Hz band] during loop-noise or sine: the person does not hold still "
        "(default 0, as the thesis assumes for its stability measurements)",
    )
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="length of each trial [s] (default 60)")
    p.add_argument(
        "--start",
        choices=("steady", "rest"),
        default="steady",
        help="steady: a sine or human-sine run starts in its periodic steady state, exact from the first sample "
        "(default); rest: from rest, with the transient (the human arm's slow mode lasts tens of seconds)",
    )
    p.add_argument("--trials", type=int, default=4, help="independent trials (default 4, as the thesis averages)")
    add_sensor_args(p)
    p.add_argument("--out", metavar="DIR", help="log folder (default logs/<axis>-<arch>-<excitation>/)")
    p.add_argument("--json", action="store_true", help="print the simulation.json object instead of the summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign._util import check_output, to_json
    from compdesign.measure.logs import write_logs
    from compdesign.measure.simulate import experiment_meta, parse_excitation, simulate

    problem = load_from_args(args)
    controller, comp, design = controller_from_args(args, problem)
    excitation = parse_excitation(args.excitation, args.amplitude, args.bandwidth, args.motion)
    sensors = sensors_from_args(args)
    axis = axis_name(args, problem)
    out = args.out or f"logs/{axis}-{args.arch}-{excitation.kind}"
    check_output(out, "--out", "dir")  # before the simulation
    bar = None
    if not (args.quiet or args.json):
        from tqdm import tqdm

        bar = tqdm(total=100, unit="%", desc="simulate", file=sys.stderr, leave=False)

    def progress(frac: float) -> None:
        if bar is not None:
            bar.update(int(100 * frac) - bar.n)

    try:
        sim = simulate(
            problem,
            args.arch,
            controller,
            excitation,
            sensors,
            args.duration,
            args.trials,
            args.seed,
            progress=progress,
            start=args.start,
        )
    finally:
        if bar is not None:
            bar.close()
    meta = experiment_meta(problem, args.arch, axis, comp, design, sim)
    paths = write_logs(sim, out, meta)
    if args.json:
        print(to_json({**meta, "files": [p.name for p in paths[:-1]]}))
        return 0
    x = sim.signals["x_m_m"]
    print(
        f"axis {axis} · arch {args.arch} · {excitation.kind} · {sim.trials} × {meta['duration_s']:g} s at "
        f"T = {problem.T:g} s · {controller.precision} · seed {args.seed}"
    )
    print(
        f"  controller: {controller.source}; sensors: {sensors.position_bits} bits over {sensors.position_range_m:g} m, "
        f"{sensors.force_noise_n:g} N rms, delay {sensors.delay_samples} samples"
    )
    print(f"  |x_m| max {abs(x).max():.4g} m, rms {x.std():.4g} m; |f_h| max {abs(sim.signals['f_h_n']).max():.4g} N")
    print(f"  wrote {len(paths) - 1} logs and {paths[-1]}")
    return 0
