"""Figures of a run (paper Fig. 1, 7) and of a directory of runs (paper Figs. 2-6, A1, A2).

matplotlib with the Agg backend; lengths in d, forces in m g.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import analysis as an  # noqa: E402


# ----------------------------------------------------------------------------- one run
def profile_intervals(x, segf, width=10.0):
    """Fig. 7's local forces: [(label, mean segment force (n_seg, 2))] over successive `width` d
    intervals of displacement x, each interval the samples have covered at least half of (the
    label says where a partly covered last one ends)."""
    out = []
    x_end = float(x.max()) if len(x) else 0.0
    for a in np.arange(0.0, x_end, width):
        b = a + width
        sel = (x >= a) & (x < b)
        if sel.any() and x[sel].max() - a >= 0.5 * width:
            out.append((f"{a:g}-{b if b <= x_end + 1e-9 else x_end:.4g} d", segf[sel].mean(axis=0)))
    return out


def plot_run(path, out_png, steady_from=None, steady_to=None):
    """Fig. 1a (F_d, F_l vs displacement, window shaded, steady means dashed, shapes every
    2.5 d on top), Fig. 1b (superposed steady shapes) and Fig. 7b,c (local f_d, f_l vs arc
    length, averaged over 10 d displacement intervals) of one run file. The steady window is the
    run's unless steady_from/steady_to (d) are given. Returns out_png."""
    with an._open(path) as f:
        d_f, L_f, E_f, rho, g, h, s0, s1 = an.run_parameters(f)
        s0 = s0 if steady_from is None else float(steady_from)
        s1 = s1 if steady_to is None else float(steady_to)
        ser = f["series"]
        x, fd, fl = (ser[k][()] for k in ("displacement", "drag", "lift"))
        nodes = f["fiber/nodes"][()]
        segf = f["fiber/segment_force"][()] if "fiber/segment_force" in f else None
        name = an.read_config(f).get("run", {}).get("name", Path(path).stem)
    n = min(len(x), len(fd), len(fl), len(nodes))
    x, fd, fl, nodes = x[:n], fd[:n], fl[:n], nodes[:n]
    try:
        summ = an.summarize(x, fd, fl, nodes, d_f=d_f, L_f=L_f, E_f=E_f, rho=rho, g=g, h=h,
                            steady_from=s0, steady_to=s1)
    except ValueError:
        summ = None
    mid = nodes.shape[1] // 2
    rel = nodes - nodes[:, mid:mid + 1, :]  # shapes relative to the pulling node

    fig = plt.figure(figsize=(12, 9), constrained_layout=True)
    gs = fig.add_gridspec(3, 3, height_ratios=[0.35, 1.3, 1.2])
    ax_sh = fig.add_subplot(gs[0, :])
    ax_f = fig.add_subplot(gs[1, :])

    # Fig. 1a: forces
    ax_f.plot(x, fd, lw=0.6, color="C0", label="$F_d$")
    ax_f.plot(x, fl, lw=0.6, color="C3", label="$F_l$")
    ax_f.axvspan(s0, s1, color="0.85", zorder=0, label="steady window")
    if summ:
        ax_f.axhline(summ["drag_mean"], ls="--", color="C0")
        ax_f.axhline(summ["lift_mean"], ls="--", color="C3")
        ax_f.set_title(f"{name}: $F_d$={summ['drag_mean']:.4g}±{summ['drag_sem']:.2g}, "
                       f"$F_l$={summ['lift_mean']:.4g}±{summ['lift_sem']:.2g}, "
                       f"$\\lambda$={summ['lambda']:.3g}, $R_g$={summ['Rg']:.3g}, "
                       f"$\\chi$={summ['chi']:.3g}", fontsize=9)
    xmax = max(float(x.max()) if n else 0.0, s1)
    ax_f.set_xlim(0, xmax)
    ax_f.set_xlabel(r"displacement $\Delta x$ [d]")
    ax_f.set_ylabel("force [m g]")
    ax_f.legend(loc="upper left", fontsize=8)

    # shapes every 2.5 d along the top, scaled to fit their slot
    scale = 2.0 / max(L_f, 1e-9)
    for xk in np.arange(0.0, xmax + 1e-9, 2.5):
        if n == 0:
            break
        k = int(np.argmin(np.abs(x - xk)))
        ax_sh.plot(xk + scale * rel[k, :, 0], scale * rel[k, :, 1], color="k", lw=1,
                   clip_on=False)
    ax_sh.set_xlim(0, xmax)
    ax_sh.set_ylim(-1.2, 1.2)
    ax_sh.set_aspect("equal", adjustable="box")
    ax_sh.axis("off")

    # Fig. 1b: superposed steady shapes
    ax_b = fig.add_subplot(gs[2, 0])
    win = (x >= s0) & (x <= s1)
    for k in np.flatnonzero(win):
        ax_b.plot(rel[k, :, 0], rel[k, :, 1], color="k", lw=0.5, alpha=0.15)
    ax_b.set_aspect("equal", adjustable="datalim")
    ax_b.set_title(f"steady shapes ({win.sum()} samples)", fontsize=9)
    ax_b.set_xlabel("x - x_pull [d]")
    ax_b.set_ylabel("y - y_pull [d]")

    # Fig. 7b,c: local forces against arc length from the pulling node
    ax_d, ax_l = fig.add_subplot(gs[2, 1]), fig.add_subplot(gs[2, 2])
    if segf is not None and len(segf):
        m = min(n, len(segf))
        seg_len = np.linalg.norm(np.diff(nodes[0], axis=0), axis=1)
        s_nodes = np.concatenate([[0.0], np.cumsum(seg_len)])
        s_seg = 0.5 * (s_nodes[1:] + s_nodes[:-1]) - s_nodes[mid]
        for label, fmean in profile_intervals(x[:m], segf[:m]):
            ax_d.plot(s_seg, fmean[:, 0], marker=".", lw=1, label=label)
            ax_l.plot(s_seg, fmean[:, 1], marker=".", lw=1, label=label)
        ax_d.legend(fontsize=7)
    else:
        for ax in (ax_d, ax_l):
            ax.text(0.5, 0.5, "no /fiber/segment_force", ha="center", transform=ax.transAxes)
    for ax, lab in ((ax_d, "$f_d$ (+x)"), (ax_l, "$f_l$ (+y)")):
        ax.axhline(0, color="0.6", lw=0.5)
        ax.set_xlabel("arc length from pulling node s [d]")
        ax.set_ylabel(f"{lab} per segment [m g]")
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return str(out_png)


# ----------------------------------------------------------------------------- a directory
def _get(r, k, default=None):
    return r.get(k, default)


def _is_disk(r):
    return _get(r, "fiber.kind", "fiber") == "disk"


def _is_rigid(r):
    return not _is_disk(r) and bool(_get(r, "fiber.rigid", False))


def _flexible(records):
    return [r for r in records if not _is_disk(r) and not _is_rigid(r)]


def _by_length(recs):
    groups = defaultdict(list)
    for r in recs:
        groups[round(float(r["L_f"]), 3)].append(r)
    return dict(sorted(groups.items()))


def _arr(recs, f):
    return np.array([f(r) for r in recs], dtype=float)


def _scatter_by_length(ax, recs, fx, fy, fyerr=None):
    for i, (L, grp) in enumerate(_by_length(recs).items()):
        yerr = _arr(grp, fyerr) if fyerr else None
        ax.errorbar(_arr(grp, fx), _arr(grp, fy), yerr=yerr, fmt="o", ms=4, color=f"C{i % 10}",
                    label=f"$L_f$={L:g}")


def report(directory, out_dir):
    """The paper's figures from the runs under directory; PNGs and report.md in out_dir.

    Only figures with data are drawn. Returns the written paths (report.md last).
    """
    recs = an.collect_runs(directory)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flex, disks = _flexible(recs), [r for r in recs if _is_disk(r)]
    rigid = [r for r in recs if _is_rigid(r)]
    written, lines = [], [f"# warpfiber report\n\nRuns found under `{directory}`: {len(recs)} "
                          f"({len(flex)} flexible fibers, {len(rigid)} rigid fibers, "
                          f"{len(disks)} disks).\n"]

    def save(fig, fname, text, nruns):
        p = out / fname
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(str(p))
        lines.append(f"![{fname}]({fname})\n\n{text} ({nruns} runs)\n")

    def new(xlabel, ylabel, logx=False):
        fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if logx:
            ax.set_xscale("log")
        return fig, ax

    P = lambda r: r["rho_g_h"]  # noqa: E731
    if flex:
        lam = np.linspace(0.0, max(_arr(flex, lambda r: r["lambda"])) * 1.1, 200)
        fig, ax = new(r"$\lambda$ [d]", r"$F_d/(\rho g h d)$ [d]")
        _scatter_by_length(ax, flex, lambda r: r["lambda"], lambda r: r["drag_mean"] / P(r),
                           lambda r: r["drag_sem"] / P(r))
        ax.plot(lam, an.cd_law(lam) * lam, "k--", label="Eq. (1)+(3)")
        ax.legend(fontsize=7)
        save(fig, "fig2a_drag_vs_lambda.png", "Fig. 2a: drag force scaled by the pressure "
             "against lambda = S_x S_y / L_f, with the drag law C_d(lambda) lambda", len(flex))

    if flex or disks:
        allr = flex + disks
        lam = np.linspace(0.05, max(_arr(allr, lambda r: r["lambda"])) * 1.1, 200)
        fig, ax = new(r"$\lambda$ [d]", r"$C_d$")
        if flex:
            _scatter_by_length(ax, flex, lambda r: r["lambda"], lambda r: r["Cd"],
                               lambda r: r["drag_sem"] / (P(r) * r["lambda"]))
        if disks:
            ax.plot(_arr(disks, lambda r: r["lambda"]), 2.1 * _arr(disks, lambda r: r["Cd"]),
                    "kD", ms=5, label=r"disks, $C_d\times 2.1$")
        ax.plot(lam, an.cd_law(lam), "k--", label=r"Eq. (3): $C_\infty$=3.8, $\alpha_0$=2.6, "
                r"$\tilde\lambda$=2")
        ax.legend(fontsize=7)
        save(fig, "fig2b_cd_vs_lambda.png", "Fig. 2b: drag coefficient against lambda with the "
             "fit of Eq. (3); disks (if any) rescaled by 2.1 as in the paper", len(allr))

    if flex:
        xl = _arr(flex, lambda r: r["lambda"] ** 2 / r["Rg"])
        fig, ax = new(r"$\lambda^2/R_g$ [d]", r"$F_l/(\rho g h d)$ [d]")
        _scatter_by_length(ax, flex, lambda r: r["lambda"] ** 2 / r["Rg"],
                           lambda r: r["lift_mean"] / P(r), lambda r: r["lift_sem"] / P(r))
        xx = np.linspace(0, xl.max() * 1.1, 50)
        ax.plot(xx, 2.0 * xx, "k--", label="Eq. (4), $C_l$=2")
        ax.legend(fontsize=7)
        save(fig, "fig3_lift_vs_lambda2_rg.png", "Fig. 3: lift force scaled by the pressure "
             "against lambda^2/R_g, with C_l = 2", len(flex))

        c = _arr(flex, lambda r: r["chi"])
        cc = np.logspace(np.log10(c.min()) - 0.5, np.log10(c.max()) + 0.5, 200)
        fig, ax = new(r"$\chi$", r"$2\lambda/L_f$", logx=True)
        _scatter_by_length(ax, flex, lambda r: r["chi"], lambda r: 2 * r["lambda"] / r["L_f"])
        ax.plot(cc, an.lambda_of_chi(cc, 2.0), "k--", label="Eq. (6)")
        ax.legend(fontsize=7)
        save(fig, "fig4a_lambda_vs_chi.png", "Fig. 4a: lambda/(L_f/2) against chi with Eq. (6) "
             "(alpha = 0.85, chi_l = 0.17)", len(flex))

        fig, ax = new(r"$\chi$", r"$\sqrt{12}R_g/L_f$", logx=True)
        _scatter_by_length(ax, flex, lambda r: r["chi"],
                           lambda r: np.sqrt(12) * r["Rg"] / r["L_f"])
        ax.plot(cc, an.rg_of_chi(cc, np.sqrt(12)), "k--", label="Eq. (7)")
        ax.legend(fontsize=7)
        save(fig, "fig4b_rg_vs_chi.png", "Fig. 4b: R_g/(L_f/sqrt 12) against chi with Eq. (7) "
             "(chi_Rg = 0.13)", len(flex))

        fig, ax = new(r"$\chi$", r"$F_l/F_d$", logx=True)
        _scatter_by_length(ax, flex, lambda r: r["chi"],
                           lambda r: r["lift_mean"] / r["drag_mean"])
        for i, L in enumerate(_by_length(flex)):
            ax.plot(cc, an.lift_to_drag_law(cc, L), "--", color=f"C{i % 10}")
        ax.plot(cc, an.lift_to_drag_law(cc), "k-", label="long-fiber limit")
        ax.legend(fontsize=7)
        save(fig, "fig6_lift_to_drag_vs_chi.png", "Fig. 6: lift-to-drag ratio against chi, "
             "Eq. (8) per fiber length (dashed) and the long-fiber limit (solid)", len(flex))

    # Appendix A1: rigid frictional fibers at fixed angles, grouped by length
    fric = [r for r in rigid if float(r["fiber.friction"]) != 0]
    angled = {L: g for L, g in _by_length(fric).items()
              if len({float(r["fiber.angle"]) for r in g}) >= 2}
    if angled:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        nr = 0
        for i, (L, grp) in enumerate(angled.items()):
            byang = defaultdict(list)
            for r in grp:
                byang[float(r["fiber.angle"])].append(r)
            th = np.array(sorted(byang))
            nr += len(grp)
            for ax, key in ((a1, "drag_mean"), (a2, "lift_mean")):
                ax.plot(th, [np.mean([r[key] for r in byang[t]]) for t in th], "o-",
                        color=f"C{i % 10}", label=f"$L_f$={L:g}")
        for ax, lab in ((a1, "$F_d$ [m g]"), (a2, "$F_l$ [m g]")):
            ax.set_xlabel(r"angle $\theta$ [deg]")
            ax.set_ylabel(lab)
            ax.legend(fontsize=7)
        save(fig, "figA1_rigid_vs_angle.png", "Fig. A1: drag and lift on rigid fibers held "
             "at a fixed angle of attack", nr)

    # Appendix A2: rigid fibers along the drag direction, against length
    along = [r for r in rigid if abs(float(r["fiber.angle"])) < 1e-9]
    if along:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        for sel, style, lab in ((lambda r: float(r["fiber.friction"]) != 0, "o", "frictional"),
                                (lambda r: float(r["fiber.friction"]) == 0, "^", "frictionless")):
            grp = [r for r in along if sel(r)]
            if grp:
                L = _arr(grp, lambda r: r["L_f"])
                a1.plot(L, _arr(grp, lambda r: r["drag_mean"]), style, label=lab)
                a2.plot(L, _arr(grp, lambda r: r["drag_mean"] / (P(r) * r["L_f"])), style,
                        label=lab)
        LL = np.linspace(0.5, max(_arr(along, lambda r: r["L_f"])) * 1.1, 200)
        a2.plot(LL, an.cd_law(LL, Cinf=0.5, alpha0=4.9, lam_tilde=4.9), "k--",
                label=r"Eq. (3): $C_\infty$=0.5, $\alpha_0$=4.9, $\tilde\lambda$=4.9")
        a1.set_ylabel("$F_d$ [m g]")
        a2.set_ylabel(r"$F_d/(\rho g h d L_f)$")
        for ax in (a1, a2):
            ax.set_xlabel("$L_f$ [d]")
            ax.legend(fontsize=7)
        save(fig, "figA2_rigid_drag_vs_length.png", "Fig. A2: drag on rigid fibers aligned "
             "with the drag (theta = 0) against their length, frictionless ones as triangles",
             len(along))

    md = out / "report.md"
    md.write_text("\n".join(lines))
    written.append(str(md))
    return written

