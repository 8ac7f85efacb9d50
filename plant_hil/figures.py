"""PNG figures of a run, laid out like the paper's Figs. 3-8, plus torque and speeds."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_figures(out_dir: Path, trace: dict[str, np.ndarray], summary: dict) -> list[Path]:
    """Write slip error (Figs. 3/5), mu estimate (4/6), Lyapunov estimates (7), switching (8), torque, speeds."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t = trace["time_s"]
    kind = summary.get("controller", "").upper()
    paths = []

    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax[0].plot(t, trace["slip"], label="slip (true)")
    ax[0].plot(t, trace["slip_target"], "k--", label="target")
    ax[0].set_ylabel("slip (-)")
    ax[0].set_ylim(-0.05, 1.05)
    ax[0].legend(loc="upper right")
    ax[1].plot(t, trace["slip_target"] - trace["slip"])
    ax[1].set_ylabel("slip error lambda_d - lambda")
    ax[1].set_xlabel("time since braking started (s)")
    ax[0].set_title(f"{kind}: slip control, IAE {summary['iae']:.4f} on {summary['iae_window_s']}")
    paths.append(_save(fig, out_dir / "slip.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, trace["mu_true"], "k", lw=2, label="true road mu_H")
    ax.plot(t, trace["mu_hat"], label="mu-hat (used)")
    if np.isfinite(trace["theta_ls"]).any():
        ax.plot(t, trace["theta_ls"], alpha=0.5, lw=0.8, label="LS estimate (40)")
    for m in summary.get("model_bank_mu", []):
        ax.axhline(m, color="grey", ls=":", lw=0.8)
    ax.set_ylim(0, 1.3)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("peak friction")
    ax.set_title(f"{kind}: friction estimate (paper Figs. 4/6)")
    ax.legend(loc="upper right")
    paths.append(_save(fig, out_dir / "mu.png"))

    v_names = [n for n in trace if n.startswith("V_")]
    if any(np.isfinite(trace[n]).any() for n in v_names):
        fig, ax = plt.subplots(figsize=(8, 4))
        for n, mu in zip(v_names, [None] + summary.get("model_bank_mu", [])):
            ax.semilogy(t, trace[n], lw=0.9, label=n if mu is None else f"{n} (mu {mu})")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("estimated V2 (41)")
        ax.set_ylim(bottom=1e-12)  # below this the estimate is exact to rounding: nothing to read
        ax.set_title(f"{kind}: estimated Lyapunov values (paper Fig. 7)")
        ax.legend(loc="upper right", fontsize=8)
        paths.append(_save(fig, out_dir / "lyapunov.png"))

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.step(t, trace["active_model"], where="post")
    ax.set_yticks(range(0, len(summary.get("model_bank_mu", [])) + 1))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("model index")
    ax.set_title(f"{kind}: switching sequence (paper Fig. 8), {len(summary.get('switches', []))} switches")
    paths.append(_save(fig, out_dir / "switching.png"))

    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax[0].plot(t, trace["torque_cmd_nm"], lw=0.8, label="commanded")
    ax[0].plot(t, trace["torque_applied_nm"], lw=1.2, label="applied")
    ax[0].set_ylabel("brake torque (N m)")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, trace["vehicle_speed_mps"], label="vehicle v")
    ax[1].plot(t, trace["wheel_linear_speed_mps"], lw=0.8, label="wheel w r")
    ax[1].set_ylabel("speed (m/s)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(loc="upper right")
    paths.append(_save(fig, out_dir / "torque_speed.png"))
    return paths


def compare_figure(path: Path, runs: dict[str, tuple[dict[str, np.ndarray], dict]]) -> Path:
    """ACS against ACM: slip and mu-hat on one page."""
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for kind, (trace, summary) in runs.items():
        t = trace["time_s"]
        ax[0].plot(t, trace["slip"], lw=0.9, label=f"{kind.upper()} (IAE {summary['iae']:.4f})")
        ax[1].plot(t, trace["mu_hat"], lw=0.9, label=kind.upper())
        ax[2].plot(t, trace["torque_applied_nm"], lw=0.9, label=kind.upper())
    first = next(iter(runs.values()))[0]
    ax[0].plot(first["time_s"], first["slip_target"], "k--", lw=0.8, label="target")
    ax[1].plot(first["time_s"], first["mu_true"], "k", lw=2, label="true mu_H")
    ax[0].set_ylabel("slip (-)")
    ax[0].set_ylim(-0.05, 1.05)
    ax[1].set_ylabel("mu-hat")
    ax[2].set_ylabel("applied torque (N m)")
    ax[2].set_xlabel("time since braking started (s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
    return _save(fig, path)
