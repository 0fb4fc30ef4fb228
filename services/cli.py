"""The ``propwatch`` command line.

Building the parser imports no numpy or numba (a second of CPU and ~90 MB for every command,
``propwatch status`` included): each command imports the twin, the simulator and the rest when it
runs; the choices it offers come from services.choices.
"""

import argparse
import sys

from services import commands, demo, evaluate_cli, offline
from services.choices import MODEL_NAMES


def _add_reproduce(sub) -> None:
    rep = sub.add_parser("reproduce", help="reproduce a figure of the paper")
    rep_sub = rep.add_subparsers(dest="target", required=True)
    sim = rep_sub.add_parser(
        "paper-sim",
        help="the paper's Fig. 5 simulation (kinematic model)",
        description="The paper's simulation: kinematic model, faults (0.5, 0.3) from t = 5 s. "
        "'--ordering paper --no-guard' is the authors' own code, step for step.",
    )
    sim.add_argument("--ordering", choices=("predictive", "paper"), default="predictive")
    sim.add_argument("--adapt", type=float, default=0.999, help="noise adaptation a (1 = off)")
    sim.add_argument("--lam", type=float, default=0.995, help="forgetting factor lambda")
    sim.add_argument("--dt", type=float, default=0.001, help="time step, s")
    sim.add_argument("--duration", type=float, default=20.0, help="simulated time, s")
    sim.add_argument("--guard", action=argparse.BooleanOptionalAction, default=True, help="excitation guard")
    sim.add_argument("--noise", action="store_true", help="add process and measurement noise")
    sim.add_argument("--seed", type=int, default=0, help="noise seed (with --noise)")
    sim.add_argument("--csv", action="store_true", help="print every filter step as CSV")
    sim.set_defaults(run=_run_paper_sim)


def _run_paper_sim(args) -> int:
    from services.sim.papersim import FAULT_TRUE, run_paper_sim, settle_times
    from services.twin.aekf import AekfConfig

    config = AekfConfig(ordering=args.ordering, adapt=args.adapt, lam=args.lam, guard=args.guard)
    result = run_paper_sim(config, dt_s=args.dt, duration_s=args.duration, noise_seed=args.seed if args.noise else None)
    out = sys.stdout
    if args.csv:
        out.write("t_s,theta_a,theta_r,theta_a_true,theta_r_true\n")
        for t, (a, r), (a_true, r_true) in zip(result.t_s, result.theta, result.theta_true):
            out.write(f"{t:.6f},{a:.9g},{r:.9g},{a_true:g},{r_true:g}\n")
        return 0
    noise = f"noise seed {args.seed}" if args.noise else "no noise"
    out.write(
        f"paper-sim: ordering={args.ordering} adapt={args.adapt} lambda={args.lam} "
        f"guard={'on' if args.guard else 'off'} dt={args.dt} s, {args.duration} s, {noise}\n"
        f"true fault (theta_a, theta_r) = ({FAULT_TRUE[0]}, {FAULT_TRUE[1]}) from t = 5 s\n"
    )
    active = (result.theta_true != 0.0).any(axis=1)
    for j, (name, times) in enumerate(settle_times(result).items()):
        values = result.theta[active, j]
        t = result.t_s[active]
        lo, hi = int(values.argmin()), int(values.argmax())

        def when(value):
            return "never" if value is None else f"t = {value:.3f} s"

        out.write(
            f"{name}: first within 0.05 at {when(times['first_within_s'])}, "
            f"stays within from {when(times['settled_s'])}; "
            f"range while faulty {values[lo]:+.4f} (t = {t[lo]:.3f} s) .. {values[hi]:+.4f} (t = {t[hi]:.3f} s); "
            f"final {result.theta[-1, j]:+.4f}\n"
        )
    return 0


def _add_program(sub) -> None:
    prog = sub.add_parser(
        "program",
        help="print the AEKF step traced for a model, as Python",
        description="The straight-line program the twin runs each step for a model: every scalar "
        "operation of the AEKF recursion, inputs and outputs by name.",
    )
    prog.add_argument("--model", choices=MODEL_NAMES, required=True)
    prog.add_argument(
        "--tuning",
        choices=("twin", "paper"),
        default="twin",
        help="the twin's tuning, or the paper's reference tuning (with noise adaptation)",
    )
    prog.set_defaults(run=_run_program)


def _run_program(args) -> int:
    from services.twin.aekf import AekfConfig, program_source
    from services.twin.models import MODELS
    from services.twin.twin import TwinConfig

    config = TwinConfig(model=args.model).tuning if args.tuning == "twin" else AekfConfig()
    sys.stdout.write(program_source(MODELS[args.model](), config))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="propwatch", description="Propeller-fault digital twins for a fleet of ASVs.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_reproduce(sub)
    _add_program(sub)
    offline.add_parsers(sub)
    commands.add_parsers(sub)
    demo.add_parser(sub)
    evaluate_cli.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:
        print(f"propwatch: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `propwatch ... --csv | head`
        return 0


if __name__ == "__main__":
    sys.exit(main())
