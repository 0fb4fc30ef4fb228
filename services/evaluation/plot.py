"""The campaign's figure (matplotlib, optional: ``pip install propwatch[evaluate]``): detection
delay against true loss, and estimated loss against true loss."""

from services.alerting.rule import CRITICAL_LOSS, WARNING_LOSS

NEEDS = "the plot needs matplotlib: pip install propwatch[evaluate]"


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def plot_report(report: dict, path: str) -> None:
    """Write the two panels to ``path`` (PNG); raises RuntimeError without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    except ImportError:
        raise RuntimeError(NEEDS) from None
    runs = [r for r in report["runs"] if r["fault_kind"] != "healthy"]
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax_delay, ax_est = fig.subplots(1, 2)
    for key, marker, label in (("pending_delay_s", "o", "first pending"), ("firing_delay_s", "^", "first firing")):
        points = [(r["loss"], r[key]) for r in runs if r["expected_alert"] and r[key] is not None]
        if points:
            ax_delay.scatter(*zip(*points), marker=marker, alpha=0.6, label=label)
    missed = [r["loss"] for r in runs if r["missed"]]
    if missed:
        top = max([r["firing_delay_s"] or 0.0 for r in runs] + [40.0])
        ax_delay.scatter(missed, [top] * len(missed), marker="x", color="red", label="missed (no firing)")
    ax_delay.axhline(30.0, ls="--", lw=0.8, color="grey", label="30 s target")
    ax_delay.axhline(10.0, ls=":", lw=0.8, color="grey", label="10 s (dead, pending critical)")
    ax_delay.set(xlabel="true loss (final)", ylabel="delay from onset, s", title="detection delay")
    ax_delay.legend(fontsize="small")
    lo_hi = [-0.1, 1.05]
    ax_est.plot(lo_hi, lo_hi, color="black", lw=0.8, label="y = x")
    for level in (WARNING_LOSS, CRITICAL_LOSS):
        ax_est.axhline(level, ls="--", lw=0.8, color="orange" if level == WARNING_LOSS else "red")
        ax_est.axvline(level, ls="--", lw=0.8, color="orange" if level == WARNING_LOSS else "red")
    for side_kind, color, label in (("faulty", "C0", "faulty side"), ("healthy", "C2", "healthy side")):
        xs, ys = [], []
        for r in report["runs"]:
            for side in ("port", "stbd"):
                faulty = r["side"] in (side, "both")
                if (side_kind == "faulty") == faulty and r["final_estimate"][side] is not None:
                    xs.append(r["final_true"][side])
                    ys.append(r["final_estimate"][side])
        if xs:
            ax_est.scatter(xs, ys, s=12, alpha=0.6, color=color, label=label)
    ax_est.set(
        xlabel="true loss", ylabel="estimated loss (mean of the last 60 s)", title="estimate", xlim=lo_hi, ylim=lo_hi
    )
    ax_est.legend(fontsize="small")
    fig.savefig(path, format="png", dpi=110)
