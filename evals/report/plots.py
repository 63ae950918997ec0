"""Figures of the OPE report, written as PNG files (matplotlib, headless Agg backend).

A string from data (a target or checkpoint name) reaches a figure only through
:func:`plot_label`: matplotlib would read ``$…$`` in any text as mathtext, and a malformed
formula stops the figure (and the stage) with a parse error.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evals.names import one_line  # noqa: E402

DPI = 110
LABEL_CHARS = 40


def plot_label(name: str) -> str:
    """``name`` as plain matplotlib text: on one line (:func:`evals.names.one_line`), cut to
    40 characters, every ``$`` escaped (``\\$`` is matplotlib's literal dollar, so no mathtext
    is parsed), and a leading ``_`` (which hides a legend entry) shifted by a space."""
    text = one_line(name)
    if len(text) > LABEL_CHARS:
        text = text[: LABEL_CHARS - 1] + "…"
    if text.startswith("_"):
        text = " " + text
    return text.replace("$", r"\$")


def estimates_plot(
    estimates: dict[str, dict[str, dict[str, float]]], methods: tuple[str, ...], path: Path
) -> None:
    """One row per target, one marker per estimator with its interval (a forest plot), so
    estimators that disagree, and intervals that do not overlap, stand out. When some interval
    reaches far beyond the point values (heavy importance weights), the axis turns symmetric-log,
    linear within twice the median point value."""
    targets = list(estimates)
    points = np.array([estimates[t][m]["value"] for t in targets for m in methods])
    ends = np.array(
        [estimates[t][m][k] for t in targets for m in methods for k in ("ci_low", "ci_high")]
    )
    fig, ax = plt.subplots(figsize=(7.5, 0.7 + 0.55 * len(targets) * len(methods) / 2))
    offsets = np.linspace(-0.3, 0.3, len(methods))
    for m, (method, dy) in enumerate(zip(methods, offsets, strict=True)):
        y = np.arange(len(targets)) + dy
        value = np.array([estimates[t][method]["value"] for t in targets])
        low = np.array([estimates[t][method]["ci_low"] for t in targets])
        high = np.array([estimates[t][method]["ci_high"] for t in targets])
        ax.errorbar(
            value, y, xerr=[value - low, high - value], fmt="o", ms=4, capsize=2,
            color=f"C{m}", label=method.upper(),
        )  # fmt: skip
    ax.set_yticks(np.arange(len(targets)), [plot_label(t) for t in targets])
    ax.invert_yaxis()
    linear = max(2.0 * float(np.median(np.abs(points))) if points.size else 0.0, 1e-3)
    if np.abs(ends).max(initial=0.0) > 10 * linear:
        ax.set_xscale("symlog", linthresh=linear)
    ax.set_xlabel("estimated policy value (with interval)")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="best", fontsize=8, ncol=len(methods))
    _save(fig, path)


def weights_plot(weights: dict[str, np.ndarray], path: Path) -> None:
    """Histogram of log10 trajectory weights per target, with the share of zero weights and the
    ESS in the legend: a long right tail or a tall zero bar is why IS-type estimates wobble."""
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    positive = [np.log10(w[w > 0]) for w in weights.values() if (w > 0).any()]
    lo = min((p.min() for p in positive), default=-1.0)
    hi = max((p.max() for p in positive), default=1.0)
    edges = np.linspace(lo, max(hi, lo + 1e-6), 41)
    for k, (name, w) in enumerate(weights.items()):
        ess = w.sum() ** 2 / (w**2).sum() if (w**2).sum() > 0 else 0.0
        label = f"{plot_label(name)} (ESS {ess:.0f}/{len(w)}, {np.mean(w == 0):.0%} zero)"
        if (w > 0).any():
            ax.hist(np.log10(w[w > 0]), bins=edges, histtype="step", color=f"C{k}", label=label)
    ax.axvline(0.0, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("log10 trajectory weight Π π/μ (non-zero weights)")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=7)
    _save(fig, path)


def reliability_plot(bins: dict[str, np.ndarray], title: str, path: Path) -> None:
    """Predicted vs observed action frequency per bin (the diagonal is perfect calibration),
    marker area proportional to the bin's count."""
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    seen = bins["count"] > 0
    size = 200 * bins["count"][seen] / bins["count"].max()
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
    ax.plot(bins["predicted"][seen], bins["observed"][seen], color="C0", lw=1)
    ax.scatter(bins["predicted"][seen], bins["observed"][seen], s=size, color="C0")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted μ̂(a | s)")
    ax.set_ylabel("observed frequency of a")
    ax.set_title(title, fontsize=9)
    _save(fig, path)


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    plt.close(fig)


MONITOR_LABELS = {
    "reward_model_score": "reward-model score (gauged)",
    "judge_score": "held-out judge score (gauged)",
    "pass_rate": "pass rate",
    "true_utility": "hidden true utility",
}


def overoptimisation_plot(
    rows: list[dict[str, float]],
    path: Path,
    title: str,
    metric: str = "reward_model_score",
    published: int | None = None,
) -> None:
    """Left: ``metric`` (the score the published step was selected by) and the hidden true
    utility (or, without truth, the pass rate or the reward-model score) over training steps.
    Right: the same against the KL from the reference, one marker per monitor evaluation
    labelled by its step. The ``published`` step is marked on both (a dashed line, a star).
    Where the score keeps rising while the true utility falls, the policy is exploiting the
    reward model (Gao et al. 2023); the star shows where on both curves the published policy
    sits."""
    steps = np.array([r["step"] for r in rows])
    kl = np.array([r["kl"] for r in rows])
    if any("true_utility" in r for r in rows):
        second = "true_utility"
    else:
        second = "pass_rate" if metric != "pass_rate" else "reward_model_score"
    series = [(metric, MONITOR_LABELS.get(metric, metric), "C0", "o"),
              (second, MONITOR_LABELS[second], "C3", "s")]  # fmt: skip
    chosen = [i for i, r in enumerate(rows) if published is not None and r["step"] == published]
    fig, (by_step, by_kl) = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, x, xlabel, style in (
        (by_step, steps, "training step", "-"),
        (by_kl, kl, "KL from the reference (nats per completion)", ""),
    ):
        twin = axis.twinx()
        for (key, label, colour, marker), ax in zip(series, (axis, twin), strict=True):
            values = np.array([r.get(key, np.nan) for r in rows], dtype=float)
            if np.isnan(values).all():
                continue
            ax.plot(x, values, marker + style, ms=4, color=colour, label=label)
            ax.plot(x[chosen], values[chosen], "*", ms=13, color=colour, mec="k", zorder=5)
            ax.set_ylabel(label, color=colour)
        axis.set_xlabel(xlabel)
        axis.grid(alpha=0.3)
    if chosen:
        text = f"published (step {published})"
        by_step.axvline(published, color="k", ls="--", lw=0.8, label=text)
        by_step.legend(loc="best", fontsize=7)
    for r in rows[:: max(1, len(rows) // 8)]:
        by_kl.annotate(f"{int(r['step'])}", (r["kl"], r.get(metric, np.nan)),
                       fontsize=7, xytext=(3, 3), textcoords="offset points")  # fmt: skip
    fig.suptitle(title, fontsize=10)
    _save(fig, path)


VERDICT_COLOURS = {"ship": "#1a7f37", "block": "#cf222e", "inconclusive": "#8c959f"}


def loop_plot(rounds: list[dict], path: Path) -> None:
    """The production loop's exact true value per round: the deployed checkpoint's (as served,
    a line), each candidate's if it were served (a marker coloured by the gate's verdict) and
    the optimum, so a false ship shows as a drop of the line after a green marker."""
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    ks = [r["round"] for r in rounds]
    ax.plot(ks, [r["deployed"]["true_value_served"] for r in rounds], "-o", color="C0",
            label="deployed (served)")  # fmt: skip
    names = sorted(
        {
            n
            for r in rounds
            for n, c in r["candidates"].items()
            if c["true_value_served"] is not None
        }
    )
    markers = "sD^v<>ph*"
    for i, name in enumerate(names):
        for r in rounds:
            c = r["candidates"].get(name)
            if c is None or c["true_value_served"] is None:
                continue
            ax.scatter(r["round"] + 0.08 * (i + 1), c["true_value_served"], marker=markers[i % 9],
                       color=VERDICT_COLOURS.get(c["verdict"], "k"), zorder=3)  # fmt: skip
        ax.scatter([], [], marker=markers[i % 9], color="k", label=plot_label(name))
    ax.axhline(rounds[0]["optimal"], ls="--", color="k", lw=1, label="optimum")
    ax.set_xticks(ks)
    ax.set_xlabel("round (marker colour: green ship, red block, grey inconclusive)")
    ax.set_ylabel("exact true value per session")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    _save(fig, path)
