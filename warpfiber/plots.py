"""Figures of a run (paper Fig. 1, 7) and of a directory of runs (paper Figs. 2-6, A1, A2).

matplotlib with the Agg backend; lengths in d, forces in m g.
"""
from __future__ import annotations

import csv
import math
import os
from collections import Counter, defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import analysis as an  # noqa: E402
from .config import Config  # noqa: E402
from . import exact  # noqa: E402
from . import fits  # noqa: E402
from .runfile import open_run  # noqa: E402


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
    fig = run_figure(path, steady_from, steady_to)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return str(out_png)


def run_figure(path, steady_from=None, steady_to=None):
    """The figure of `plot_run`."""
    with open_run(path) as f:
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
    mid = nodes.shape[1] // 2  # the pulling node
    rel = _about_pull(nodes)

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
    ax_b.set_title(f"steady shapes ({_superpose(ax_b, rel, (x >= s0) & (x <= s1))} samples)", fontsize=9)
    ax_b.set_aspect("equal", adjustable="datalim")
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
    return fig


def _about_pull(nodes):
    """Each sample's node positions (samples, nodes, 2) relative to its pulling node, the middle one."""
    mid = nodes.shape[1] // 2
    return nodes - nodes[:, mid:mid + 1, :]


def _superpose(ax, rel, window) -> int:
    """The fiber's shapes (nodes relative to the pulling node) of the samples in `window` drawn
    over each other, as the paper's Fig. 1b; returns their number."""
    for k in np.flatnonzero(window):
        ax.plot(rel[k, :, 0], rel[k, :, 1], color="k", lw=0.5, alpha=0.15)
    return int(np.count_nonzero(window))


# ----------------------------------------------------------------------------- a directory
def _by_length(recs):
    groups = defaultdict(list)
    for r in recs:
        groups[round(float(r["L_f"]), 3)].append(r)
    return dict(sorted(groups.items()))


def _arr(recs, f):
    return np.array([f(r) for r in recs], dtype=float)


ETA_MARKERS = "osD^vP*Xph"  # one marker shape per bending stiffness, in order of eta


def _scatter_by_length(ax, recs, fx, fy, fyerr=None):
    """Each run a point (with its error bar), coloured by fiber length and, where the runs have
    several bending stiffnesses eta, shaped by eta (grey entries of the legend)."""
    etas = sorted({float(r["fiber.eta"]) for r in recs if r.get("fiber.eta") is not None})
    shape = {eta: ETA_MARKERS[k % len(ETA_MARKERS)] for k, eta in enumerate(etas)} if len(etas) > 1 else {}
    for i, (L, grp) in enumerate(_by_length(recs).items()):
        marks = [shape.get(r.get("fiber.eta"), "o") for r in grp]
        for n, m in enumerate(dict.fromkeys(marks)):
            sub = [r for r, mk in zip(grp, marks) if mk == m]
            ax.errorbar(_arr(sub, fx), _arr(sub, fy), yerr=_arr(sub, fyerr) if fyerr else None, fmt=m, ms=4,
                        color=f"C{i % 10}", label=f"$L_f$={L:g}" if n == 0 else None)
    for eta, m in shape.items():  # the shapes' entries of the legend
        ax.plot([], [], ls="", marker=m, ms=4, color="0.4", label=rf"$\eta$={eta:g}")


def _new(xlabel, ylabel, logx=False):
    fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if logx:
        ax.set_xscale("log")
    return fig, ax


def _coef_text(coefs):
    return ", ".join(f"{k}={v:.3g}" for k, v in coefs.items())


def _overlay(ax, x, fit, curve, eq):
    """The law's curve(x, **coefficients) with the paper's coefficients (black dashed) and,
    when `fit` (a fits.LawFit) was fitted, with the refitted ones (red); the legend says which."""
    ax.plot(x, curve(x, **fits.PAPER[fit.law]), "k--",
            label=f"paper {eq}: {_coef_text(fits.PAPER[fit.law])}")
    if not fit.skipped:
        ax.plot(x, curve(x, **fit.values()), "r-", lw=1.2,
                label=f"refit {eq}: {_coef_text(fit.values())}")
    ax.legend(fontsize=7)


class _Runs:
    """The runs of a directory by kind, and the laws refitted to them."""

    def __init__(self, records):
        self.all = records
        self.flex = [r for r in records if fits.is_flexible(r)]
        self.disks = [r for r in records if fits.is_disk(r)]
        self.rigid = [r for r in records if fits.is_rigid(r)]
        self.fits = fits.fit_all(records)
        self.fit = {f.law: f for f in self.fits}
        self.disks_by_friction = fits.fit_disk_cd_by_friction(records)  # [(mu_f, disks, fit)]


def _fig1b(runs):
    """Fig. 1b: the steady shapes of the fibers of one length (the one with the most runs, the
    longer of a tie: the study's 20.5 d) at each bending stiffness, one panel per eta in order of
    chi (the first run by file name where several share an eta: other beds), each relative to the
    pulling node (the middle one)."""
    flex = runs.flex
    if not flex:
        return None
    lengths = [r["L_f"] for r in flex]
    length = max(set(lengths), key=lambda L: (lengths.count(L), L))
    panels = {}
    for r in sorted((r for r in flex if r["L_f"] == length), key=lambda r: r["path"]):
        panels.setdefault(r.get("fiber.eta", r["chi"]), r)
    fig, axes = plt.subplots(1, len(panels), figsize=(0.6 + 2.0 * len(panels), 3.4), sharex=True, sharey=True,
                             squeeze=False, constrained_layout=True)
    for ax, r in zip(axes[0], sorted(panels.values(), key=lambda r: r["chi"])):
        with open_run(r["path"]) as f:
            x, nodes = f["series/displacement"][()], f["fiber/nodes"][()]
            window = an.run_parameters(f)[6:]  # the run's steady window, unless its summary has another
        s0, s1 = r.get("steady_from", window[0]), r.get("steady_to", window[1])
        n = min(len(x), len(nodes))
        _superpose(ax, _about_pull(nodes[:n]), (x[:n] >= s0) & (x[:n] <= s1))
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"$\\chi$ = {r['chi']:.3g}", fontsize=9)
        ax.set_xlabel("$x - x_{pull}$ [d]")
    axes[0][0].set_ylabel("$y - y_{pull}$ [d]")
    return fig, "fig1b_steady_shapes.png", (f"Fig. 1b: steady shapes of the fibers of L_f = {length:g} d, the "
                                            "samples of each run's steady window superposed, relative to the "
                                            "pulling node, one panel per bending stiffness"), len(panels)


def _fig2a(runs):
    flex = runs.flex
    if not flex:
        return None
    lam = np.linspace(0.0, max(_arr(flex, lambda r: r["lambda"])) * 1.1, 200)
    fig, ax = _new(r"$\lambda$ [d]", r"$F_d/(\rho g h d)$ [d]")
    _scatter_by_length(ax, flex, lambda r: r["lambda"], lambda r: r["drag_mean"] / fits.pressure(r),
                       lambda r: r["drag_sem"] / fits.pressure(r))
    _overlay(ax, lam, runs.fit["drag_cd"], lambda x, **c: an.cd_law(x, **c) * x, "Eq. (1)+(3)")
    return fig, "fig2a_drag_vs_lambda.png", ("Fig. 2a: drag force scaled by the pressure "
                                             "against lambda = S_x S_y / L_f, with the drag law "
                                             "C_d(lambda) lambda"), len(flex)


def _fig2b(runs):
    flex, disks = runs.flex, runs.disks
    if not (flex or disks):
        return None
    lam = np.linspace(0.05, max(_arr(flex + disks, lambda r: r["lambda"])) * 1.1, 200)
    fig, ax = _new(r"$\lambda$ [d]", r"$C_d$")
    if flex:
        _scatter_by_length(ax, flex, lambda r: r["lambda"], lambda r: r["Cd"],
                           lambda r: r["drag_sem"] / (fits.pressure(r) * r["lambda"]))
    if disks:
        k_fit = runs.fit["disk_factor"]
        ks = [("kD", fits.PAPER["disk_factor"]["k_disk"], "paper")]
        ks += [] if k_fit.skipped else [("rD", k_fit["k_disk"].value, "refit")]
        for style, k, who in ks:
            ax.plot(_arr(disks, lambda r: r["lambda"]), k * _arr(disks, lambda r: r["Cd"]),
                    style, ms=5, mfc="none" if who == "refit" else None,
                    label=rf"disks, $C_d\times {k:.3g}$ ({who})")
    _overlay(ax, lam, runs.fit["drag_cd"], an.cd_law, "Eq. (3)")
    return fig, "fig2b_cd_vs_lambda.png", ("Fig. 2b: drag coefficient against lambda with the "
                                           "fit of Eq. (3); disks (if any) rescaled by the disk "
                                           "factor (paper 2.1, and the refitted one)"), \
        len(flex) + len(disks)


def _fig2b_disks(runs):
    groups = runs.disks_by_friction  # the paper's mu_f among them if run
    if not groups:
        return None
    D = _arr([r for _, disks, _ in groups for r in disks], lambda r: r["lambda"])
    x = np.linspace(0.5 * D.min(), D.max() * 1.1, 200)
    fig, ax = _new(r"$D$ [d]", r"$C_d = F_d/(\rho g h D d)$")
    for n, (mu, disks, res) in enumerate(groups):
        paper = mu == Config().fiber.friction
        ax.errorbar(_arr(disks, lambda r: r["lambda"]), _arr(disks, lambda r: r["Cd"]),
                    yerr=_arr(disks, fits.disk_cd_sem), fmt="D", color="k" if paper else f"C{n}",
                    mfc=None if paper else "none", ms=5, capsize=2, label=rf"disks, $\mu_f$ = {mu:g}")
        if not paper and not res.skipped:
            ax.plot(x, an.cd_law(x, **res.values()), ":", color=f"C{n}",
                    label=rf"refit Eq. (3), $\mu_f$ = {mu:g}: {_coef_text(res.values())}")
    _overlay(ax, x, runs.fit["disk_cd"], an.cd_law, "Eq. (3)")
    return fig, "fig2b_disks_cd_vs_d.png", ("Fig. 2b's disks alone: C_d against D with Eq. (3) fitted to "
                                            "them (disk_cd; each grain-disk friction apart), and the paper's "
                                            "disks (the fibers' law over k_disk = 2.1)"), len(D)


def _fig3(runs):
    flex = runs.flex
    if not flex:
        return None
    xl = _arr(flex, lambda r: r["lambda"] ** 2 / r["Rg"])
    fig, ax = _new(r"$\lambda^2/R_g$ [d]", r"$F_l/(\rho g h d)$ [d]")
    _scatter_by_length(ax, flex, lambda r: r["lambda"] ** 2 / r["Rg"],
                       lambda r: r["lift_mean"] / fits.pressure(r),
                       lambda r: r["lift_sem"] / fits.pressure(r))
    _overlay(ax, np.linspace(0, xl.max() * 1.1, 50), runs.fit["lift_cl"],
             lambda x, Cl: Cl * x, "Eq. (4)")
    return fig, "fig3_lift_vs_lambda2_rg.png", ("Fig. 3: lift force scaled by the pressure "
                                                "against lambda^2/R_g, with Eq. (4)"), len(flex)


def _chi_axis(flex):
    c = _arr(flex, lambda r: r["chi"])
    return np.logspace(np.log10(c.min()) - 0.5, np.log10(c.max()) + 0.5, 200)


def _fig4a(runs):
    flex = runs.flex
    if not flex:
        return None
    fig, ax = _new(r"$\chi$", r"$2\lambda/L_f$", logx=True)
    _scatter_by_length(ax, flex, lambda r: r["chi"], lambda r: 2 * r["lambda"] / r["L_f"])
    _overlay(ax, _chi_axis(flex), runs.fit["lambda_chi"], fits.lambda_chi_law, "Eq. (6)")
    return fig, "fig4a_lambda_vs_chi.png", "Fig. 4a: lambda/(L_f/2) against chi with Eq. (6)", \
        len(flex)


def _fig4b(runs):
    flex = runs.flex
    if not flex:
        return None
    fig, ax = _new(r"$\chi$", r"$\sqrt{12}R_g/L_f$", logx=True)
    _scatter_by_length(ax, flex, lambda r: r["chi"], lambda r: np.sqrt(12) * r["Rg"] / r["L_f"])
    _overlay(ax, _chi_axis(flex), runs.fit["rg_chi"], fits.rg_chi_law, "Eq. (7)")
    return fig, "fig4b_rg_vs_chi.png", "Fig. 4b: R_g/(L_f/sqrt 12) against chi with Eq. (7)", \
        len(flex)


EQ8_LAWS = ("drag_cd", "lift_cl", "lambda_chi", "rg_chi")  # Eq. 8 composes these


def _fig6(runs):
    flex = runs.flex
    if not flex:
        return None
    cc = _chi_axis(flex)
    fig, ax = _new(r"$\chi$", r"$F_l/F_d$", logx=True)
    _scatter_by_length(ax, flex, lambda r: r["chi"], lambda r: r["lift_mean"] / r["drag_mean"])
    sets = [({k: v for law in EQ8_LAWS for k, v in fits.PAPER[law].items()}, "--", "k", "paper")]
    if not any(runs.fit[law].skipped for law in EQ8_LAWS):
        sets.append(({k: v for law in EQ8_LAWS for k, v in runs.fit[law].values().items()},
                     ":", "r", "refit"))
    for coefs, style, limit_color, who in sets:
        for i, L in enumerate(_by_length(flex)):
            ax.plot(cc, fits.lift_to_drag(cc, L, **coefs), style, color=f"C{i % 10}")
        ax.plot(cc, fits.lift_to_drag(cc, **coefs), "-", color=limit_color,
                label=f"long-fiber limit ({who})")
    ax.legend(fontsize=7)
    return fig, "fig6_lift_to_drag_vs_chi.png", (
        "Fig. 6: lift-to-drag ratio against chi, Eq. (8) per fiber length (paper's "
        "coefficients dashed, refitted dotted) and the long-fiber limit (solid)"), len(flex)


def _figA1(runs):
    """Appendix A1: rigid frictional fibers at fixed angles, grouped by length; the paper's
    angles of largest drag and lift (dashed) and the refitted ones (red, ± one sigma)."""
    fric = [r for r in runs.rigid if float(r["fiber.friction"]) != 0]
    angled = {L: g for L, g in _by_length(fric).items()
              if len({float(r["fiber.angle"]) for r in g}) >= 2}
    if not angled:
        return None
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
    for ax, force, lab in ((a1, "drag", "$F_d$ [m g]"), (a2, "lift", "$F_l$ [m g]")):
        fit = runs.fit[f"rigid_{force}_angle"]
        paper = fits.PAPER[fit.law]["theta_max"]
        ax.axvline(paper, color="k", ls="--", lw=1, label=f"paper max {paper:g}°")
        if not fit.skipped:
            c = fit["theta_max"]
            ax.axvline(c.value, color="r", lw=1, label=f"refit max {c.value:.3g}±{c.stderr:.2g}°")
            ax.axvspan(c.value - c.stderr, c.value + c.stderr, color="r", alpha=0.15)
        ax.set_xlabel(r"angle $\theta$ [deg]")
        ax.set_ylabel(lab)
        ax.legend(fontsize=7)
    return fig, "figA1_rigid_vs_angle.png", ("Fig. A1: drag and lift on rigid fibers held at a "
                                             "fixed angle of attack"), nr


def _figA2(runs):
    """Appendix A2: rigid fibers along the drag direction, against length."""
    along = [r for r in runs.rigid if abs(float(r["fiber.angle"])) < 1e-9]
    if not along:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for sel, style, lab in ((lambda r: float(r["fiber.friction"]) != 0, "o", "frictional"),
                            (lambda r: float(r["fiber.friction"]) == 0, "^", "frictionless")):
        grp = [r for r in along if sel(r)]
        if grp:
            L = _arr(grp, lambda r: r["L_f"])
            a1.plot(L, _arr(grp, lambda r: r["drag_mean"]), style, label=lab)
            a2.plot(L, _arr(grp, lambda r: r["drag_mean"] / (fits.pressure(r) * r["L_f"])), style,
                    label=lab)
    a1.set_ylabel("$F_d$ [m g]")
    a2.set_ylabel(r"$F_d/(\rho g h d L_f)$")
    for ax in (a1, a2):
        ax.set_xlabel("$L_f$ [d]")
        ax.legend(fontsize=7)
    LL = np.linspace(0.5, max(_arr(along, lambda r: r["L_f"])) * 1.1, 200)
    line = fits.fit_tip_and_sides(runs.all)
    if line is not None:  # the frictional runs as a tip force plus side friction
        label = (f"tip + sides: {line.F_tip:.0f}±{line.F_tip_err:.0f} + {line.f_side:.3g}±{line.f_side_err:.2g} "
                 f"$L_f$ ($\\chi^2$ {line.chi2:.1f}/{line.dof})")
        a1.plot(LL, line.F_tip + line.f_side * LL, "g-", lw=1, label=label)
        p = exact.fmean([fits.pressure(r) for r in fits.rigid_along(runs.all)])
        short = LL[LL >= min(_arr(along, lambda r: r["L_f"]))]  # 1 / L_f: from the shortest run on
        a2.plot(short, (line.F_tip + line.f_side * short) / (p * short), "g-", lw=1, label="tip + sides")
        a1.legend(fontsize=7)
    _overlay(a2, LL, runs.fit["rigid_length"], an.cd_law, "Eq. (3)")
    return fig, "figA2_rigid_drag_vs_length.png", (
        "Fig. A2: drag on rigid fibers aligned with the drag (theta = 0) against their length, "
        "frictionless ones as triangles; green: the frictional runs' tip force plus side friction "
        "(F_d = F_tip + f_side L_f)"), len(along)


REFERENCE_CASE = (20.5, 0.209)  # L_f [d] and chi of the paper's Figs. 1a and 7


def _fig1a7(runs):
    """Figs. 1a and 7 of the paper's reference case: `run_figure` of the flexible run nearest to
    L_f = 20.5 d, chi = 0.209 (the first by file name of several as near: other beds), if one of
    that length is among the runs."""
    near = [r for r in runs.flex if r["L_f"] == REFERENCE_CASE[0]]
    if not near:
        return None
    r = min(sorted(near, key=lambda r: r["path"]), key=lambda r: abs(math.log(r["chi"] / REFERENCE_CASE[1])))
    return run_figure(r["path"]), "fig1a7_reference_run.png", (
        f"Figs. 1a and 7: the run nearest the reference case ({Path(r['path']).stem}: L_f = {r['L_f']:g} d, "
        f"chi = {r['chi']:.3g}): forces against the displacement with shapes every 2.5 d, its steady shapes, "
        "and the local drag and lift along the fiber over 10 d of displacement each"), 1


def _realisations(runs):
    """The realisations of each config run more than once (`fits.realisation_groups`): each run's
    steady drag and lift as a fraction of its config's weighted mean (`fits.weighted_mean`) with
    its standard error, the configs side by side in order of chi, each bed of a config a colour
    (`fits.bed_id`: the same colour, the same prepared bed, only the trajectory apart)."""
    def order(group):  # by chi, those without one (rigid fibers, disks) last
        chi = group[0].get("chi", math.nan)
        return (not math.isfinite(chi), chi if math.isfinite(chi) else 0.0, group[0]["path"])

    groups = sorted(fits.realisation_groups(runs.all).values(), key=order)
    if not groups:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.28 * len(groups) + 2.0), 6.0), sharex=True,
                             constrained_layout=True)
    for ax, q in zip(axes, ("drag", "lift")):
        for x, group in enumerate(groups):
            usable = [r for r in group if fits.force_points([r], q)]
            if len(usable) < 2:
                continue
            mean = fits.weighted_mean(fits.force_points(usable, q))
            beds = list(dict.fromkeys(fits.bed_id(r) for r in group))
            for k, r in enumerate(usable):
                ax.errorbar(x + 0.5 * (k / (len(usable) - 1) - 0.5), 100 * (r[f"{q}_mean"] / mean - 1),
                            yerr=100 * r[f"{q}_sem"] / mean, fmt="o", ms=3, color=f"C{beds.index(fits.bed_id(r)) % 10}")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_ylabel(f"${fits.FORCE_NAMES[q]}$ / weighted mean − 1 [%]")
    labels = [f"{c:.2g}" if math.isfinite(c := g[0].get("chi", math.nan)) else Path(g[0]["path"]).stem for g in groups]
    axes[1].set_xticks(range(len(groups)), labels, rotation=90, fontsize=7)
    axes[1].set_xlim(-0.6, len(groups) - 0.4)
    axes[1].set_xlabel(r"config (its $\chi$, or its first run's name)")
    return fig, "realisations.png", (
        "The realisations of each config run more than once: each run's steady drag and lift against the "
        "config's weighted mean, with its standard error; one colour a bed within a config"), \
        sum(len(g) for g in groups)


LAW_FIGURES = (_fig2a, _fig2b, _fig2b_disks, _fig3, _fig4a, _fig4b, _fig6, _figA1, _figA2)  # each with the paper's law and ours
FIGURES = (_fig1a7, _fig1b, *LAW_FIGURES, _realisations)


def _left_out(sources, skipped: list) -> str:
    """The markdown list of the runs not in the report (`_left_out_lines`); "" when there are none."""
    lines = _left_out_lines(sources, skipped)
    return f"## Runs not in this report ({len(lines)})\n\n" + "\n".join(lines) + "\n\n" if lines else ""


def _left_out_lines(sources, skipped: list) -> list:
    """The runs not in the report, one markdown item each: files skipped by `collect_runs` (why),
    and runs of a source directory's sweep.csv without a file."""
    lines = [f"- `{Path(p).name}`: {why}" for p, why in skipped]
    for directory in (Path(src) for src in sources if Path(src).is_dir()):
        table = directory / "sweep.csv"
        if table.exists():
            with open(table, newline="", encoding="utf-8") as fh:
                for row in csv.DictReader(fh):
                    out = Path(row.get("out") or "")
                    if out.name and not out.exists() and not (directory / out.name).exists():
                        lines.append(f"- `{row['name']}`: no file (sweep status {row.get('status', '?')})")
    return lines


def _runs_table(recs) -> str:
    """Every run of the report, one row each (by its name), by kind, L_f and chi: its parameters
    and steady values (forces in m g with their standard errors, lengths in d (a disk's
    diameter for L_f), the fiber's tilt from the vertical in degrees, `analysis.tilt`)."""
    def kind(r):
        return "disk" if fits.is_disk(r) else "rigid" if fits.is_rigid(r) else "fiber"

    def num(v, fmt="{:.4g}"):
        return fmt.format(v) if isinstance(v, (int, float)) and math.isfinite(v) else "–"

    def fiber(r, key):  # a fiber's bending number, shape, lift coefficient and tilt: none for a disk
        return None if fits.is_disk(r) else r.get(key)

    rows = ["| run | kind | L_f (D) | η | χ | F_d | F_l | λ | R_g | C_d | C_l | tilt [°] |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(recs, key=lambda r: (kind(r), r["L_f"], r.get("chi", math.inf), r["path"])):
        rows.append(f"| `{r['name']}` | {kind(r)} | {r['L_f']:g} | {num(fiber(r, 'fiber.eta'), '{:g}')} "
                    f"| {num(fiber(r, 'chi'), '{:.3g}')} "
                    f"| {num(r.get('drag_mean'))} ± {num(r.get('drag_sem'), '{:.2g}')} "
                    f"| {num(r.get('lift_mean'))} ± {num(r.get('lift_sem'), '{:.2g}')} "
                    f"| {num(r.get('lambda'))} | {num(fiber(r, 'Rg'))} | {num(r.get('Cd'), '{:.3g}')} "
                    f"| {num(fiber(r, 'Cl'), '{:.3g}')} | {num(fiber(r, 'tilt'), '{:.1f}')} |")
    return f"## Runs ({len(recs)})\n\n" + "\n".join(rows) + "\n"


def _sources_line(sources, n_runs: int) -> str:
    """"Runs found under `DIR`: N" of one directory; of several sources, the directories and how
    many files of each parent directory were given."""
    dirs = [str(src) for src in sources if Path(src).is_dir()]
    given = Counter(str(Path(src).parent) for src in sources if not Path(src).is_dir())
    if len(sources) == 1 and dirs:
        return f"Runs found under `{dirs[0]}`: {n_runs}"
    parts = [f"`{d}`" for d in dirs] + [f"{n} file{'s' if n != 1 else ''} of `{d}`" for d, n in given.items()]
    return f"Runs from {', '.join(parts)}: {n_runs}"


def report(sources, out_dir=None):
    """The paper's figures from the runs of sources (a directory, or a list of directories and
    run files: a study put together from several sweeps), each with the paper's law and the one
    refitted to the runs (warpfiber.fits); PNGs, fits.csv and report.md in out_dir (default: the
    one directory given).

    Only figures with data are drawn. report.md also lists the run files left out (unfinished,
    failed, unreadable) and, where a directory holds a sweep.csv, the sweep's runs that have no
    file, checks the runs' standard errors (`fits.sem_check`) and ends with a table of the runs
    used. Returns the written paths (fits.csv, report.md last). Sources without a run to use
    (none finished, or all unreadable) are an error and write nothing.
    """
    sources = [sources] if isinstance(sources, (str, Path)) else list(sources)
    for src in sources:
        if not Path(src).exists():
            raise FileNotFoundError(f"{src}: no such directory or run file (give the directory of a sweep's run files)")
    if out_dir is None:
        if len(sources) != 1 or not Path(sources[0]).is_dir():
            raise ValueError("the report of several sources or of run files needs an output directory (--out)")
        out_dir = sources[0]
    skipped: list = []
    recs = an.collect_runs(sources, skipped)
    if not recs and not skipped and not any((Path(src) / "sweep.csv").exists() for src in sources):
        raise FileNotFoundError(f"{', '.join(map(str, sources))}: no run files (*.h5) and no sweep.csv in it "
                                "(give the directory of a sweep's run files)")
    if not recs:
        left = _left_out_lines(sources, skipped)
        raise ValueError(f"{', '.join(map(str, sources))}: no finished run to report ({len(left)} left out, "
                         f"first {left[0][2:].replace('`', '')})" if left else
                         f"{', '.join(map(str, sources))}: no finished run to report")
    root = os.path.commonpath([os.path.abspath(src if Path(src).is_dir() else Path(src).parent) for src in sources])
    for r in recs:  # a run's name in the report: its path below the sources' common directory
        r["name"] = str(Path(os.path.abspath(r["path"])).relative_to(root).with_suffix(""))
    runs = _Runs(recs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written, sections = [], []
    for draw in FIGURES:
        drawn = draw(runs)
        if drawn is None:
            continue
        fig, fname, text, nruns = drawn
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        written.append(str(out / fname))
        sections.append(f"![{fname}]({fname})\n\n{text} ({nruns} run{'s' if nruns != 1 else ''})\n")
    written.append(str(fits.write_csv(runs.fits, out / "fits.csv")))
    md = out / "report.md"
    md.write_text(f"# warpfiber report\n\n{_sources_line(sources, len(recs))} "
                  f"({len(runs.flex)} flexible fibers, {len(runs.rigid)} rigid fibers, "
                  f"{len(runs.disks)} disks).\n\n" + _left_out(sources, skipped) + fits.markdown(runs.fits)
                  + "\n" + fits.markdown_by_eta(fits.fit_lift_cl_by_eta(recs))
                  + fits.markdown_disks_by_friction(runs.disks_by_friction)
                  + fits.markdown_sem_check(fits.sem_check(recs))
                  + fits.markdown_realisation_check(fits.realisation_check(recs)) + "## Figures\n\n"
                  + "\n".join(sections) + "\n" + _runs_table(recs))
    written.append(str(md))
    return written
