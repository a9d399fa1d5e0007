"""Steady-state analysis of warpfiber runs (SPEC §3) and the paper's scaling laws.

Units are those of the simulation: lengths in grain diameters d, forces in m g,
densities in m / d^3, g = 1. Pure numpy/h5py; no Warp. Run files are read through
`warpfiber.runfile.open_run`; config keys a file lacks take the config key table's defaults.
"""
from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from .config import load_config_text
from .exact import fmean, fstd, fsum
from .runfile import STATUS_FINISHED, DamagedFile, FileBusy, RunFileError, open_run, status_name

SUMMARY_KEYS = ("drag_mean", "drag_std", "drag_sem", "lift_mean", "lift_std", "lift_sem",
                "Sx", "Sy", "lambda", "Rg", "chi", "Cd", "Cl")
BLOCK = 1.0  # d of displacement per block of the standard errors (SPEC §3)


# ----------------------------------------------------------------------------- shape measures
def chi(E_f, rho, g, h, d_f, L_f):
    """Elastogranular parameter chi = pi E_f / (32 rho g h) (d_f/L_f)^3 (paper Eq. chiParam)."""
    return math.pi * E_f / (32.0 * rho * g * h) * (d_f / L_f) ** 3


def fiber_extents(nodes, d_f):
    """Envelope extents (S_x, S_y) [d] of the capsule chain: node range + d_f along each axis.

    nodes: (..., n_nodes, 2). Returns two arrays of shape (...) (floats for one shape).
    """
    nodes = np.asarray(nodes, dtype=float)
    s = nodes.max(axis=-2) - nodes.min(axis=-2) + d_f
    return s[..., 0], s[..., 1]


def tilt(nodes):
    """The fiber's steady tilt [degrees]: the angle from the vertical of its mean end-to-end
    vector (first node to last, turned to point upwards), positive where the upper end leads in
    +x, the drag's direction. 0 for a fiber standing across the drag, 90 for one lying along
    it; a straight fiber's lambda = S_x S_y / L_f is largest at 45. nodes: (samples, n_nodes, 2);
    nan for fewer than 2 nodes."""
    n = np.asarray(nodes, dtype=float)
    if n.ndim != 3 or n.shape[1] < 2 or not len(n):
        return math.nan
    e = n[:, -1] - n[:, 0]
    e = np.where(e[:, 1:2] < 0, -e, e)
    return math.degrees(math.atan2(fmean(e[:, 0]), fmean(e[:, 1])))


def gyration_radius(nodes):
    """R_g = sqrt(mean_i |r_i - r_cm|^2) [d] over the nodes; nodes: (..., n_nodes, 2)."""
    nodes = np.asarray(nodes, dtype=float)
    r = nodes - np.expand_dims(fmean(nodes, axis=nodes.ndim - 2), -2)
    return np.sqrt(fmean(r[..., 0] * r[..., 0] + r[..., 1] * r[..., 1], axis=nodes.ndim - 2))


def in_window(displacement, steady_from, steady_to):
    """Which samples lie in the steady window [steady_from, steady_to] of displacement [d]
    (boolean mask; the ends widened by 1e-9 d, so that samples on them count)."""
    x = np.asarray(displacement, dtype=float)
    return (x >= steady_from - 1e-9) & (x <= steady_to + 1e-9)


def block_mean(values, displacement, block=BLOCK):
    """(mean, std, sem) of a series sampled along displacement [d].

    std is that of the raw samples (ddof=0); sem = std(block means, ddof=1)/sqrt(n_blocks)
    over consecutive blocks of `block` d starting at the first sample. A trailing block that
    the data do not cover entirely is left out of the sem; fewer than 2 blocks give sem = nan.
    """
    v = np.asarray(values, dtype=float)
    x = np.asarray(displacement, dtype=float)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean, std = fmean(v), fstd(v)
    dx = float(np.median(np.diff(x))) if x.size > 1 else 0.0
    n_blocks = int(math.floor((x[-1] - x[0] + dx) / block + 1e-9))
    idx = np.floor((x - x[0]) / block + 1e-9).astype(int)
    means = [fmean(v[idx == b]) for b in range(n_blocks) if np.any(idx == b)]
    if len(means) < 2:
        return mean, std, math.nan
    return mean, std, fstd(means, ddof=1) / math.sqrt(len(means))


def window_halves(values, displacement, block=BLOCK):
    """The difference between the means of the second and first half of a window [units of
    values] and its standard error sqrt(sem_1^2 + sem_2^2) from the halves' own block standard
    errors (`block_mean`); the halves split the window's displacement range at its middle.

    Where the block errors hold (fluctuations shorter than a block, no drift), the differences
    of many runs scatter by their standard errors: a check of the errors that SPEC §3's block
    averages give. (nan, nan) when a half holds fewer than 2 blocks.
    """
    v = np.asarray(values, dtype=float)
    x = np.asarray(displacement, dtype=float)
    if v.size < 2:
        return math.nan, math.nan
    second = x >= 0.5 * (x[0] + x[-1])
    (m1, _, s1), (m2, _, s2) = (block_mean(v[h], x[h], block) for h in (~second, second))
    s = math.hypot(s1, s2)
    return (float(m2 - m1), float(s)) if math.isfinite(s) else (math.nan, math.nan)


def summarize(displacement, drag, lift, nodes, *, d_f, L_f, E_f, rho, g, h,
              steady_from, steady_to, block=BLOCK):
    """Steady-window summary (SPEC §3/§4 /summary keys, plus n_samples and the window).

    displacement, drag, lift: (samples,); nodes: (samples, n_nodes, 2). Lengths in d,
    forces in m g. Raises ValueError when no sample lies in [steady_from, steady_to].
    """
    x = np.asarray(displacement, dtype=float)
    n = min(len(x), len(drag), len(lift), len(nodes))
    x = x[:n]
    win = in_window(x, steady_from, steady_to)
    if not win.any():
        rng = f"[{x.min():.3g}, {x.max():.3g}] d" if n else "empty"
        raise ValueError(f"steady window [{steady_from}, {steady_to}] d holds no samples; "
                         f"recorded displacement range is {rng}")
    xw = x[win]
    fd = block_mean(np.asarray(drag, dtype=float)[:n][win], xw, block)
    fl = block_mean(np.asarray(lift, dtype=float)[:n][win], xw, block)
    nw = np.asarray(nodes, dtype=float)[:n][win]
    sx, sy = fiber_extents(nw, d_f)
    Sx, Sy, Rg = fmean(sx), fmean(sy), fmean(gyration_radius(nw))
    lam = Sx * Sy / L_f
    p = rho * g * h  # hydrostatic pressure at the fiber [m g / d^2]
    out = dict(drag_mean=fd[0], drag_std=fd[1], drag_sem=fd[2],
               lift_mean=fl[0], lift_std=fl[1], lift_sem=fl[2],
               Sx=Sx, Sy=Sy, Rg=Rg, chi=chi(E_f, rho, g, h, d_f, L_f),
               Cd=fd[0] / (p * lam), Cl=fl[0] * Rg / (p * lam ** 2))
    out["lambda"] = lam
    out = {k: float(out[k]) for k in SUMMARY_KEYS}
    out.update(n_samples=int(win.sum()), steady_from=float(steady_from),
               steady_to=float(steady_to))
    return out


def window_warnings(summary, recorded_to):
    """What makes a summary's steady window fall short (list of one-line texts): the window
    lies partly beyond the recorded displacement `recorded_to` [d], or it holds fewer than two
    blocks of BLOCK d (no standard error)."""
    out = []
    s0, s1 = summary["steady_from"], summary["steady_to"]
    if s1 > recorded_to + 1e-6:
        out.append(f"the steady window {s0:g}-{s1:g} d lies partly beyond the recorded data (up to "
                   f"{recorded_to:.4g} d): the means cover {max(recorded_to - s0, 0):.4g} d only")
    if not math.isfinite(summary["drag_sem"]):
        out.append(f"the steady window {s0:g}-{min(s1, recorded_to):.4g} d holds fewer than 2 blocks of "
                   f"{BLOCK:g} d: no standard errors (drag_sem, lift_sem are missing)")
    return out


def to_json(summary) -> str:
    """A summary as strict JSON: a missing (nan) value is null."""
    return json.dumps({k: None if isinstance(v, float) and not math.isfinite(v) else v
                       for k, v in summary.items()}, allow_nan=False)


# ----------------------------------------------------------------------------- run files


def _attr(f, key, default=None):
    v = f.attrs.get(key, default)
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


def read_config(f):
    """Resolved config ({section: {key: value}}) of an open run file; keys the stored config
    lacks take the config key table's defaults."""
    name = getattr(f, "path", None) or getattr(f, "filename", "run file")
    return load_config_text(_attr(f, "config", "") or "", source=f"{name}:/config").to_dict()


def run_parameters(f):
    """(d_f, L_f, E_f, rho, g, h, steady_from, steady_to) of an open run file.

    Root attrs first (fiber_diameter, fiber_length, E_f, rho, gravity, depth_effective,
    steady_from, steady_to); missing ones are derived from the config text.
    """
    cfg = read_config(f)
    fib, bed = cfg["fiber"], cfg["bed"]
    disk = fib["kind"] == "disk"
    D = fib["disk_diameter"]
    g = _attr(f, "gravity", cfg["gravity"]["g"])
    rho = _attr(f, "rho", _attr(f, "phi", 0.81) * bed["density"])
    h = _attr(f, "depth_effective", fib["depth"] + bed["top_pressure"] / (rho * g))
    return (float(_attr(f, "fiber_diameter", D if disk else fib["diameter"])),
            float(_attr(f, "fiber_length", D if disk else fib["length"])),
            float(_attr(f, "E_f", fib["eta"] * cfg["contact"]["young"])),
            float(rho), float(g), float(h),
            float(_attr(f, "steady_from", cfg["drag"]["steady_from"])),
            float(_attr(f, "steady_to", cfg["drag"]["distance"])))


def analyze_file(path, write=True, steady_from=None, steady_to=None):
    """Summarize one run file (SPEC §4 layout); if write, store it as /summary attrs (only for
    a finished run, through warpfiber.runfile.write_summary). A window that falls short of the
    data (`window_warnings`) gives a UserWarning each."""
    from . import runfile

    with open_run(path) as f:
        d_f, L_f, E_f, rho, g, h, s0, s1 = run_parameters(f)
        n = f.n_samples
        x, fd, fl, nodes = (f.read(k, slice(0, n)) for k in
                            ("series/displacement", "series/drag", "series/lift", "fiber/nodes"))
        s0 = s0 if steady_from is None else float(steady_from)
        s1 = s1 if steady_to is None else float(steady_to)
        summary = summarize(x, fd, fl, nodes, d_f=d_f, L_f=L_f, E_f=E_f, rho=rho, g=g, h=h,
                            steady_from=s0, steady_to=s1)
        status, stored = f.status, f.summary
        same_window = (s0, s1) == (stored.get("steady_from"), stored.get("steady_to"))
        # a compact copy keeps one bed snapshot: its run's floor slip stands for the same window
        summary["floor_slip"] = stored.get("floor_slip", np.nan) if "compact" in f.attrs and same_window \
            else floor_slip(f, s0, s1)
    for text in window_warnings(summary, float(x.max())):
        warnings.warn(f"{path}: {text}", stacklevel=2)
    if stored.keys() == summary.keys() and all(np.isclose(stored[k], v, rtol=0, atol=0, equal_nan=True)
                                               for k, v in summary.items()):
        pass  # stored already
    elif write and status not in (STATUS_FINISHED, None):
        print(f"warpfiber: summary not stored: {path} is {status_name(status)}, not finished", file=sys.stderr)
    elif write:
        try:
            runfile.write_summary(path, summary)
        except FileBusy as e:  # another process writes the file: the summary is returned, not stored
            print(f"warpfiber: summary not stored: {e}", file=sys.stderr)
    return summary


def floor_slip(f, steady_from, steady_to):
    """Mean x velocity of the bottom layer of grains (centres below 1 d) over the steady window,
    in units of the drag velocity, from the bed snapshots (minimum image across the period).
    Near 0 when the flat floor holds the bed; a bed that slides along with the fiber makes the
    drag measurement meaningless. nan if fewer than two snapshots fall in the window."""
    if "bed/positions" not in f or "bed/snapshot_time" not in f:
        return float("nan")
    t = f["bed/snapshot_time"][()]
    n = min(len(t), f["bed/positions"].shape[0])
    cfg = read_config(f)
    v, box = cfg["drag"]["velocity"], cfg["bed"]["length"]
    rows = np.nonzero(in_window(t[:n] * v, steady_from, steady_to))[0]
    if len(rows) < 2:
        return float("nan")
    pos = f["bed/positions"][rows[0]:rows[-1] + 1]
    bottom = pos[0, :, 1] < 1.0
    dx = np.diff(pos[:, bottom, 0], axis=0)
    dx -= box * np.round(dx / box)
    return float(fmean(fsum(dx, axis=0)) / (t[rows[-1]] - t[rows[0]]) / v)


def format_summary(summary, reference=None):
    """Readable table of a summary; with `reference` (e.g. the paper's values), side by side."""
    keys = [k for k in SUMMARY_KEYS + ("n_samples", "steady_from", "steady_to") if k in summary]
    keys += [k for k in summary if k not in keys]
    ref = reference or {}
    head = f"{'quantity':<12}{'value':>14}"
    if reference is not None:
        head += f"{'reference':>14}{'ratio':>9}"
    lines = [head, "-" * len(head)]
    for k in keys:
        v = summary[k]
        line = f"{k:<12}{v:>14.6g}" if isinstance(v, (int, float)) else f"{k:<12}{v!s:>14}"
        if reference is not None and k in ref:
            r = ref[k]
            ratio = f"{v / r:9.3f}" if isinstance(v, (int, float)) and r else f"{'':>9}"
            line += f"{r:>14.6g}{ratio}"
        lines.append(line)
    return "\n".join(lines)


# ----------------------------------------------------------------------------- paper laws
def cd_law(lam, Cinf=3.8, alpha0=2.6, lam_tilde=2.0):
    """Drag coefficient C_d = Cinf [1 + alpha0 exp(-lambda / (lam_tilde d))] (paper Eq. eq_cd)."""
    return Cinf * (1.0 + alpha0 * np.exp(-np.asarray(lam, dtype=float) / lam_tilde))


def drag_law(lam, rho, g, h):
    """Drag force F_d = C_d(lambda) rho g h lambda d [m g] (paper Eqs. eq_fd, eq_cd)."""
    return cd_law(lam) * rho * g * h * np.asarray(lam, dtype=float)


def lift_law(lam, Rg, rho, g, h, Cl=2.0):
    """Lift force F_l = C_l rho g h lambda^2 / R_g d [m g], C_l = 2 (paper Eq. eq_fl)."""
    return Cl * rho * g * h * np.asarray(lam, dtype=float) ** 2 / np.asarray(Rg, dtype=float)


def lambda_of_chi(chi, L_f, alpha=0.85, chi_l=0.17):
    """lambda = [1 - alpha exp(-chi/chi_l)] L_f/2 [d] (paper Eq. eq_lamChi)."""
    return (1.0 - alpha * np.exp(-np.asarray(chi, dtype=float) / chi_l)) * L_f / 2.0


def rg_of_chi(chi, L_f, chi_rg=0.13):
    """R_g = [1 - 0.5 exp(-chi/chi_rg)] L_f/sqrt(12) [d] (paper Eq. eq_RcChi)."""
    return (1.0 - 0.5 * np.exp(-np.asarray(chi, dtype=float) / chi_rg)) * L_f / math.sqrt(12)


def lift_to_drag_law(chi, L_f=None, Cl=2.0, Cinf=3.8):
    """F_l/F_d = (C_l/C_d) lambda/R_g from chi (paper Eq. lift2drag).

    With L_f = None, the long-fiber limit C_d = Cinf (independent of L_f).
    """
    lam_n = lambda_of_chi(chi, 1.0)
    rg_n = rg_of_chi(chi, 1.0)
    cd = Cinf if L_f is None else cd_law(lam_n * L_f, Cinf=Cinf)
    return Cl / cd * lam_n / rg_n


# ----------------------------------------------------------------------------- directories
def _window(f, steady_from, steady_to):
    """drag_half_diff, drag_half_sem, lift_half_diff, lift_half_sem (`window_halves`; nan where
    the window is too short) and tilt (`tilt`) of an open run file's steady window."""
    n = f.n_samples
    x = f.read("series/displacement", slice(0, n))
    win = in_window(x, steady_from, steady_to)
    out = {"tilt": tilt(f.read("fiber/nodes", slice(0, n))[win])}
    for q in ("drag", "lift"):
        out[f"{q}_half_diff"], out[f"{q}_half_sem"] = window_halves(
            f.read(f"series/{q}", slice(0, n))[win], x[win])
    return out


def run_files(sources) -> list:
    """The run files of sources (a path or a list of them): a directory's *.h5 (recursively), a
    file itself; sorted, each once. A source that does not exist raises FileNotFoundError."""
    paths = set()
    for src in [sources] if isinstance(sources, (str, Path)) else sources:
        src = Path(src)
        if src.is_dir():
            paths.update(src.rglob("*.h5"))
        elif src.is_file():
            paths.add(src)
        else:
            raise FileNotFoundError(f"{src}: no such file or directory")
    return sorted(paths)


def physics_key(cfg: dict) -> str:
    """What makes two runs realisations of one config: every section of the resolved config but
    [run] (name, seed, device, file) and [output] (what is recorded), and but the Verlet lists'
    contact.skin (which non-touching pairs the lists carry: the same forces, summed in another
    order), as canonical JSON."""
    kept = {sec: v for sec, v in cfg.items() if sec not in ("run", "output")}
    kept["contact"] = {k: v for k, v in kept.get("contact", {}).items() if k != "skin"}
    return json.dumps(kept, sort_keys=True)


def collect_runs(sources, skipped: list | None = None):
    """One flat record per run file of sources (`run_files`: directories searched recursively,
    files taken as they are).

    Keys: path, the config sections fiber/bed/drag/contact/gravity as "section.key", physics
    (`physics_key`: the same for the realisations of one config), the root
    attrs phi, rho, chi, version, device, dt, n_grains, n_nodes when present, rho_g_h (pressure
    at the fiber, m g/d^2), the /summary values (computed, not written, when absent), the
    halves of the steady window (`window_halves`: drag_half_diff, drag_half_sem, lift_half_diff,
    lift_half_sem) and the fiber's steady tilt (`tilt`, degrees).
    Files of failed or unfinished runs, too short for the steady window, or unreadable, are
    skipped with a warning (and (path, reason) appended to `skipped` when given).
    """
    records = []
    for path in run_files(sources):
        try:
            with open_run(path) as f:
                if f.status not in (STATUS_FINISHED, None):  # None: a file without /status (not a run of ours)
                    reason = f"its run is {status_name(f.status)} ({f.message or 'no message'})"
                    warnings.warn(f"skipping {path}: {reason}")
                    if skipped is not None:
                        skipped.append((str(path), reason))
                    continue
                cfg = read_config(f)
                d_f, L_f, E_f, rho, g, h, s0, s1 = run_parameters(f)
                rec = {"path": str(path)}
                for k in ("phi", "rho", "chi", "version", "device", "dt", "n_grains", "n_nodes"):
                    if k in f.attrs:
                        rec[k] = _attr(f, k)
                for sec in ("fiber", "bed", "drag", "contact", "gravity"):
                    rec.update({f"{sec}.{k}": v for k, v in cfg.get(sec, {}).items()})
                rec["physics"] = physics_key(cfg)
                rec.update(d_f=d_f, L_f=L_f, E_f=E_f, rho=rho, g=g, h=h, rho_g_h=rho * g * h)
                rec.update(_window(f, s0, s1))
                summ = {k: _attr(f["summary"], k) for k in f["summary"].attrs} \
                    if "summary" in f and len(f["summary"].attrs) else None
            if summ is None or "drag_mean" not in summ:
                summ = analyze_file(path, write=False)
        except (ValueError, OSError, KeyError, DamagedFile, RunFileError) as e:
            warnings.warn(f"skipping {path}: {e}")
            if skipped is not None:
                skipped.append((str(path), str(e)))
            continue
        rec.update(summ)
        records.append(rec)
    return records
