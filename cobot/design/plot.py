"""The paper's figure of the front: (p, q) space, F^max and M^max against lambda, F-M space."""

from __future__ import annotations

from pathlib import Path

from cobot.design.nbi import PAPER_TABLE, Front


def plot_front(front: Front, path: str | Path) -> Path:
    """Write a PNG of the front with the paper's three panels; returns the path.

    Panel (a) also draws the NBI line between the shadow minima; panel (c)
    marks the paper's table rows for comparison.
    """
    import matplotlib

    matplotlib.use("Agg")  # no display needed, and safe in worker processes
    import matplotlib.pyplot as plt

    path = Path(path)
    lam = [pt.lam for pt in front.points]
    p = [pt.design.p for pt in front.points]
    q = [pt.design.q for pt in front.points]
    f = [pt.design.F_max for pt in front.points]
    m = [pt.design.M_max for pt in front.points]
    sh = front.shadow
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))

    ax[0].plot([sh.p_star, sh.p0], [sh.q0, sh.q_star], "--", color="0.6", label="NBI line")
    ax[0].plot([sh.p_star, sh.p0], [sh.q0, sh.q_star], "s", color="0.3", label="shadow minima")
    ax[0].plot(p, q, "o", ms=3, label="NBI($\\lambda$)")
    ax[0].set_xlabel("p = max$_i$ $\\|b_i\\|^2$")
    ax[0].set_ylabel("q = max$_i$ $\\|c_i\\|^2$")
    ax[0].set_title("(a) objective space")
    ax[0].legend(fontsize=8)

    ax[1].plot(lam, f, "o-", ms=3, color="C0")
    ax[1].set_xlabel("$\\lambda$")
    ax[1].set_ylabel("$F^{max}$", color="C0")
    twin = ax[1].twinx()
    twin.plot(lam, m, "s-", ms=3, color="C1")
    twin.set_ylabel("$M^{max}$", color="C1")
    ax[1].set_title("(b) $F^{max}$ and $M^{max}$ against $\\lambda$")

    ax[2].plot(f, m, "o", ms=3, label="this front")
    ax[2].plot(
        [r[3] for r in PAPER_TABLE], [r[4] for r in PAPER_TABLE], "x", color="k", label="paper"
    )
    ax[2].set_xlabel("$F^{max}$ (units of $K_1$)")
    ax[2].set_ylabel("$M^{max}$ (units of $K_1$ m)")
    ax[2].set_title("(c) $(F^{max}, M^{max})$ space")
    ax[2].legend(fontsize=8)

    s = front.settings
    fig.suptitle(
        f"d = {s.problem.d_m:g} m, K2/K1 = {s.problem.ratio_m:g} m, "
        f"|phi| <= {s.problem.phi_max_deg:g} deg, shadow: {sh.mode}, "
        f"{len(front.points)} lambdas",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
