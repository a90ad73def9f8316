"""``compdesign measure``: transparency, loop response and margins from logs and sine experiments."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from compdesign.cli.common import (
    RAW,
    Parser,
    add_compensator_args,
    add_problem_args,
    axis_name,
    compensator_from_args,
    load_from_args,
)
from compdesign.cli.simulate import add_sensor_args, controller_from_args, sensors_from_args

if TYPE_CHECKING:
    from compdesign.measure.estimators import ModelContext
    from compdesign.measure.logs import LogSet


def _spectral_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--min-coherence",
        type=float,
        default=0.9,
        metavar="G2",
        help="coherence γ² below which a point is not used (default 0.9)",
    )
    p.add_argument(
        "--segment",
        type=float,
        default=16.0,
        metavar="S",
        help="Welch segment [s], rounded to a power of two of samples (default 16)",
    )
    p.add_argument(
        "--points-per-decade",
        type=float,
        default=48.0,
        metavar="N",
        help="frequency smoothing: adjacent bins are averaged into points at least 1/N decade wide "
        "(default 48; 0 keeps every bin)",
    )
    p.add_argument(
        "--out",
        metavar="FILE.json",
        help="where to write the JSON (and the PNG beside it); default DIR/measure-<what>.json",
    )
    p.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True, help="write the PNG (default on)")
    p.add_argument("--json", action="store_true", help="print one strict-JSON object instead of the summary")
    # the model to compare with, for logs without a simulation.json (a real device)
    add_problem_args(p, arch=False)
    p.add_argument("--arch", choices=("open", "closed"), help="architecture of the model (device logs)")
    add_compensator_args(p, design=True)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "measure",
        help="estimate transparency, loop response and margins from logs (thesis chapter III)",
        description="Turn logs (compdesign simulate, or a real device's in the same schema) into the thesis's "
        "measurements: the transparency by Welch H1 with coherence and confidence bounds, the loop "
        "response from loop-noise logs, and the margins by sine experiments at the loop break point.",
        formatter_class=RAW,
    )
    what = p.add_subparsers(dest="what", metavar="WHAT", parser_class=Parser)
    what.required = True

    t = what.add_parser(
        "transparency",
        help="transparency and its ±3 dB band from human-noise (or loop-noise) logs",
        description="Estimate the transmitted impedance Z_t = -S_xF/S_xx from the sensed x_m and F_h (Welch H1, "
        "Hann window, spectra averaged over trials, then divided), the transparency Z_t/Ze, its "
        "coherence and 95 % bounds (Bendat & Piersol), and the ±3 dB band on the points whose "
        "coherence is at least --min-coherence, with its uncertainty. --transparency thesis estimates "
        "G_transp = C*G_m from loop-noise logs instead. Compares with the model of the same definition "
        "on the exact discrete loop (from DIR/simulation.json, or --axis/--problem, --arch and the "
        "compensator flags for device logs). Writes JSON and PNG.",
        epilog="example: compdesign measure transparency logs/phi-closed/ --json",
        formatter_class=RAW,
    )
    t.add_argument("dir", metavar="DIR", help="log folder (trial-*.parquet or *.csv, optional simulation.json)")
    t.add_argument(
        "--transparency",
        choices=("impedance", "thesis"),
        default="impedance",
        help="impedance: Z_t/Ze from human-noise logs (default; what force/position logs measure); "
        "thesis: G_transp = C*G_m (eq. 2-13), estimated from loop-noise logs (or, on human-noise logs, the "
        "thesis's own motion-to-force procedure, compared with the G_transp model)",
    )
    _spectral_args(t)
    t.set_defaults(func=run_transparency)

    lp = what.add_parser(
        "loop",
        help="loop frequency response from loop-noise logs, and where its phase is unusable",
        description="Estimate L = -S_dx/S_dd from loop-noise logs (the loop broken at B, d injected, x_m sensed) "
        "with coherence and 95 % bounds, and report the frequency ranges where the coherence is below "
        "--min-coherence: there the phase is too noisy to read margins from.",
        epilog="example: compdesign measure loop logs/phi-closed-loop-noise/",
        formatter_class=RAW,
    )
    lp.add_argument("dir", metavar="DIR", help="log folder of a loop-noise experiment")
    _spectral_args(lp)
    lp.set_defaults(func=run_loop)

    m = what.add_parser(
        "margins",
        help="GM and PM by sine experiments at the loop break point",
        description="The thesis's margin method on the virtual experiment: sinusoids at the loop break point B, "
        "L measured from each steady state by a single-bin DFT over whole periods; a logarithmic sweep "
        "brackets the gain crossover (|L| = 1) and the phase crossover (angle L = -180 deg), the "
        "secant (Illinois) refines them, at most 20 experiments in all. Compared with the exact "
        "discrete loop's margins.",
        epilog="example: compdesign measure margins --axis phi --arch closed --design results/phi-closed.json "
        "--noise default --json",
        formatter_class=RAW,
    )
    add_problem_args(m)
    add_compensator_args(m, design=True)
    add_sensor_args(m)
    m.add_argument(
        "--amplitude", type=float, default=0.005, metavar="M", help="sine amplitude at B [m] (default 0.005)"
    )
    m.add_argument(
        "--motion",
        type=float,
        default=0.0,
        metavar="M",
        help="random voluntary motion during the experiments [m rms, 10 Hz band] (default 0, as the thesis assumes)",
    )
    m.add_argument("--sweep", default="0.3:300", metavar="LO:HI", help="bracketing sweep range [Hz] (default 0.3:300)")
    m.add_argument(
        "--logs",
        nargs="+",
        metavar="DIR",
        help="measure from existing sine-experiment logs instead (a device's, or simulate --excitation sine:F): "
        "one experiment per trial, the crossovers interpolated between them; the model flags give the comparison",
    )
    m.add_argument("--out", metavar="FILE.json", help="also write the JSON here")
    m.add_argument("--json", action="store_true", help="print one strict-JSON object instead of the summary")
    m.set_defaults(func=run_margins)


# --------------------------------------------------------------------------- helpers
def _model(args: argparse.Namespace, logs: LogSet) -> ModelContext:
    """The model context: the flags when a problem is named, else the logs' simulation.json, else none."""
    from compdesign.errors import CompdesignError
    from compdesign.measure.estimators import ModelContext
    from compdesign.measure.simulate import model_context_from_meta

    if args.axis or args.problem:
        if args.arch is None:
            raise CompdesignError("--axis/--problem need --arch to build the model")
        problem = load_from_args(args)
        comp, label = compensator_from_args(args, problem)
        return ModelContext(problem, args.arch, comp, label)
    if logs.meta is not None:
        return model_context_from_meta(logs.meta, str(Path(args.dir) / "simulation.json"))
    raise CompdesignError(
        f"{args.dir}: no simulation.json: name the model with --axis/--problem and --arch "
        "(its Ze normalises the estimate)"
    )


def _write(args: argparse.Namespace, name: str, data: dict, plot: Callable[[dict, str | Path], Path]) -> list[Path]:
    from compdesign._util import to_json, write_atomic

    out = Path(args.out) if args.out else Path(args.dir) / f"measure-{name}.json"
    paths = [write_atomic(out, to_json(data) + "\n")]
    if args.plot:
        paths.append(plot(data, out.with_suffix(".png")))
    return paths


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


# --------------------------------------------------------------------------- commands
def run_transparency(args: argparse.Namespace) -> int:
    from compdesign._util import clean_json, to_json
    from compdesign.measure.estimators import measure_transparency
    from compdesign.measure.logs import read_logs
    from compdesign.measure.plots import plot_transparency

    logs = read_logs(args.dir)
    model = _model(args, logs)
    result = measure_transparency(
        logs,
        args.transparency,
        model.problem.Ze,
        model.problem.Be,
        model.problem.band_db,
        args.min_coherence,
        args.segment,
        args.points_per_decade,
        model,
    )
    data = clean_json(result.to_dict())
    paths = _write(args, f"transparency-{args.transparency}", data, plot_transparency)
    if args.json:
        print(to_json(data))
        return 0
    print(
        f"{args.dir}: {len(logs.trials)} trials, T = {logs.sample_period_s:g} s, definition {args.transparency}, "
        f"estimate {data['estimator']}"
    )
    print(
        f"  band {data['band_hz']:.4g} Hz [{data['band_low_hz']:.4g}, {data['band_high_hz']:.4g}] "
        f"(limited by {data['band_limited_by']}; coherence ≥ {args.min_coherence:g})"
    )
    mod = data["model"]
    if mod is not None:
        print(
            f"  model (exact discrete loop): band {mod['band_hz']:.4g} Hz ({_fmt(mod['band_rel_error'], '+.1%')}); "
            f"on {mod['coherent_points']} coherent points max |Δ| {_fmt(mod['max_abs_error_db'], '.3f')} dB, "
            f"{_fmt(mod['max_abs_error_deg'], '.2f')}°"
        )
    print("\n".join(f"  wrote {p}" for p in paths))
    return 0


def run_loop(args: argparse.Namespace) -> int:
    from compdesign._util import clean_json, to_json
    from compdesign.measure.estimators import measure_loop
    from compdesign.measure.logs import read_logs
    from compdesign.measure.plots import plot_loop

    logs = read_logs(args.dir)
    model = _model(args, logs) if (args.axis or args.problem or logs.meta is not None) else None
    data = clean_json(measure_loop(logs, args.min_coherence, args.segment, args.points_per_decade, model).to_dict())
    paths = _write(args, "loop", data, plot_loop)
    if args.json:
        print(to_json(data))
        return 0
    ranges = ", ".join(f"{lo:.3g}–{hi:.3g} Hz" for lo, hi in data["unusable_hz"]) or "none"
    print(f"{args.dir}: loop L = -S_dx/S_dd over {len(data['freq_hz'])} points")
    print(f"  phase unusable (coherence < {args.min_coherence:g}): {ranges}")
    if data["worst_phase_bound_deg"] is not None:
        print(f"  there the 95 % phase bound reaches ±{data['worst_phase_bound_deg']:.1f}°")
    print("\n".join(f"  wrote {p}" for p in paths))
    return 0


def run_margins(args: argparse.Namespace) -> int:
    from compdesign._util import clean_json, to_json, write_atomic
    from compdesign.analysis.evaluation import evaluate
    from compdesign.errors import CompdesignError
    from compdesign.measure.estimators import margins_from_logs, measure_margins
    from compdesign.measure.logs import read_logs

    problem = load_from_args(args)
    controller, comp, _ = controller_from_args(args, problem)
    if args.logs:
        result = margins_from_logs([read_logs(d) for d in args.logs])
    else:
        try:
            lo, hi = (float(v) for v in args.sweep.split(":"))
        except ValueError:
            raise CompdesignError(f"--sweep {args.sweep}: expected LO:HI in Hz, e.g. 0.3:300") from None
        result = measure_margins(
            problem,
            args.arch,
            controller,
            sensors_from_args(args),
            args.seed,
            args.amplitude,
            lo,
            hi,
            motion_m=args.motion,
        )
    exact = evaluate(problem, args.arch, comp, loops=("discrete",)).to_dict(axis_name(args, problem))
    ref = exact["loops"]["discrete"]
    data = result.to_dict()
    data["model"] = {
        "loop": "discrete",
        "gm_db": ref["gm_db"],
        "gm_hz": ref["gm_hz"],
        "pm_deg": ref["pm_deg"],
        "pm_hz": ref["pm_hz"],
        "gm_error_db": None if None in (data["gm_db"], ref["gm_db"]) else data["gm_db"] - ref["gm_db"],
        "pm_error_deg": None if None in (data["pm_deg"], ref["pm_deg"]) else data["pm_deg"] - ref["pm_deg"],
    }
    data = clean_json(data)
    if args.out:
        write_atomic(args.out, to_json(data) + "\n")
    if args.json:
        print(to_json(data))
        return 0
    mod = data["model"]
    print(
        f"axis {axis_name(args, problem)} · arch {args.arch} · sine experiments at B · "
        f"{'logs ' + ' '.join(args.logs) if args.logs else 'noise ' + args.noise} · "
        f"{controller.precision}"
    )
    print(
        f"  GM {_fmt(data['gm_db'], '.3f')} dB at {_fmt(data['gm_hz'], '.4g')} Hz   (exact discrete "
        f"{_fmt(mod['gm_db'], '.3f')} dB, Δ {_fmt(mod['gm_error_db'], '+.3f')} dB; {data['experiments_gm']} experiments)"
    )
    print(
        f"  PM {_fmt(data['pm_deg'], '.3f')}° at {_fmt(data['pm_hz'], '.4g')} Hz   (exact discrete "
        f"{_fmt(mod['pm_deg'], '.3f')}°, Δ {_fmt(mod['pm_error_deg'], '+.3f')}°; {data['experiments_pm']} experiments)"
    )
    print(f"  {data['experiments']} sine experiments in all")
    return 0
