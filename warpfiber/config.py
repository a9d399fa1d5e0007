"""Run configuration: TOML files, ``section.key=value`` overrides and strict validation (SPEC §4).

Every key is optional; its default is the paper's reference value. The section dataclasses below
are the key table: each field carries its default, a checker and a one-line meaning, which drive
defaults, validation, :func:`describe_keys` and :meth:`Config.to_toml`. All checks run before any
work starts and every error names the offending key (``ConfigError.key``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = [
    "ConfigError", "Config", "RunConfig", "BedConfig", "FiberConfig", "ContactConfig",
    "DragConfig", "TimeConfig", "GravityConfig", "OutputConfig", "PrepConfig",
    "load_config", "load_config_text", "parse_override", "describe_keys", "SECTIONS",
]

BED_KEY_VERSION = 4  # bump when the prepared-bed format or preparation procedure changes


class ConfigError(ValueError):
    """Invalid configuration. ``.key`` is ``"section.key"`` (or ``"section"``); str() names it first."""

    def __init__(self, key: str, message: str, label: str | None = None):
        self.key = key
        self.message = message
        self.label = label if label is not None else key
        super().__init__(f"{self.label}: {message}")

    def __reduce__(self):
        return (ConfigError, (self.key, self.message, self.label))

    def with_suffix(self, suffix: str) -> "ConfigError":
        return ConfigError(self.key, self.message + suffix, self.label)


# ----------------------------------------------------------------------------- value checkers
class _Invalid(Exception):
    """Raised by a checker; the section turns it into a ConfigError naming the key."""


def _fmt(v: Any) -> str:
    """A value as TOML text (used in error messages and by to_toml)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        out = []
        for ch in v:
            if ch in '"\\':
                out.append("\\" + ch)
            elif ord(ch) < 0x20 or ord(ch) == 0x7F:
                out.append("\\u%04x" % ord(ch))
            else:
                out.append(ch)
        return '"' + "".join(out) + '"'
    return repr(v)


def _checker(allowed: str, fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
    fn.allowed = allowed  # type: ignore[attr-defined]
    return fn


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num(lo: float | None = None, hi: float | None = None, lo_incl=False, hi_incl=False):
    """A finite real number (ints accepted, bools not) in the given range."""
    if lo is not None and hi is not None:
        text = f"a number in {'[' if lo_incl else '('}{lo:g}, {hi:g}{']' if hi_incl else ')'}"
    elif lo is not None:
        text = f"a number {'>=' if lo_incl else '>'} {lo:g}"
    else:
        text = "a number"

    def check(v):
        if not _is_num(v) or not math.isfinite(v):
            raise _Invalid
        v = float(v)
        if lo is not None and (v < lo if lo_incl else v <= lo):
            raise _Invalid
        if hi is not None and (v > hi if hi_incl else v >= hi):
            raise _Invalid
        return v

    return _checker(text, check)


def _int_ge0(v):
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise _Invalid
    return v


def _choice(*options: str):
    def check(v):
        if v not in options or not isinstance(v, str):
            raise _Invalid
        return v
    return _checker("one of " + ", ".join(_fmt(o) for o in options), check)


def _string(nonempty: bool):
    def check(v):
        if not isinstance(v, str) or (nonempty and not v):
            raise _Invalid
        return v
    return _checker("a non-empty string" if nonempty else "a string", check)


def _bool(v):
    if not isinstance(v, bool):
        raise _Invalid
    return v


def _device(v):
    if not isinstance(v, str) or not re.fullmatch(r"auto|cpu|cuda(:\d+)?", v):
        raise _Invalid
    return v


_pos = _num(0.0)
_nonneg = _num(0.0, lo_incl=True)
_dt_num = _num(0.0)


def _dt(v):
    return v if v == "auto" and isinstance(v, str) else _dt_num(v)


def _nonneg_or_unset(unset: str):
    """A checker of a number >= 0 or None (unset: what is used instead)."""
    return _checker(f"a number >= 0 (unset: {unset})", lambda v: None if v is None else _nonneg(v))


MAX_FIBER_SUBSTEPS = 64


def _substeps(v):
    if v == "auto" and isinstance(v, str):
        return v
    if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_FIBER_SUBSTEPS:
        raise _Invalid
    return v


_checker("an integer >= 0", _int_ge0)
_checker("true or false", _bool)
_checker('one of "auto", "cpu", "cuda", "cuda:N"', _device)
_checker('a number > 0 or "auto"', _dt)
_checker(f'an integer in [1, {MAX_FIBER_SUBSTEPS}] or "auto"', _substeps)


def _k(default: Any, check: Callable[[Any], Any], doc: str, shown: str | None = None):
    """One key of the table: default, checker, meaning (and how to show the default in docs)."""
    return field(default=default, metadata={"check": check, "doc": doc, "shown": shown})


class _Section:
    """Mixin: runs each field's checker on construction (normalising ints to floats)."""

    _section = ""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            try:
                object.__setattr__(self, f.name, f.metadata["check"](v))
            except _Invalid:
                raise ConfigError(f"{self._section}.{f.name}",
                                  f"must be {f.metadata['check'].allowed}, got {_fmt(v)}") from None
        self._cross_check()

    def _cross_check(self):
        pass


# ----------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class RunConfig(_Section):
    _section = "run"
    name: str = _k("reference", _string(True), "run name; default output file is `<name>.h5`")
    seed: int = _k(0, _int_ge0, "random seed (grain sizes, deposit)")
    device: str = _k("auto", _device, "Warp device; auto = CUDA if available, else CPU")
    out: str = _k("", _string(False), 'HDF5 output path; "" = `<name>.h5` in the current directory')


@dataclass(frozen=True)
class BedConfig(_Section):
    _section = "bed"
    length: float = _k(200.0, _pos, "L_x, box length along x (periodic), in d")
    height: float = _k(50.0, _pos, "L_y, bed height after trimming, in d")
    polydispersity: float = _k(0.1, _num(0.0, 0.5, lo_incl=True), "p: diameters uniform in d(1 ± p)")
    density: float = _k(6 / math.pi, _pos, "grain density rho_g (6/pi: unit sphere has mass 1)",
                        shown="6/π ≈ 1.90986")
    top_pressure: float = _k(0.0, _nonneg, "pressure of a rigid top wall in m g/d²; 0 = free surface")


@dataclass(frozen=True)
class FiberConfig(_Section):
    _section = "fiber"
    kind: str = _k("fiber", _choice("fiber", "disk"), "intruder: flexible fiber or rigid disk")
    length: float = _k(20.5, _pos, "L_f, fiber length incl. rounded ends, in d (20.5 → 40 segments)")
    diameter: float = _k(0.5, _pos, "d_f, fiber diameter, in d")
    eta: float = _k(0.1, _pos, "stiffness ratio E_f / E_c")
    depth: float = _k(22.0, _pos, "h, depth of the fiber centre below the bed surface, in d")
    angle: float = _k(90.0, _num(0.0, 180.0, True, True), "angle to the drag direction x, degrees")
    rigid: bool = _k(False, _bool, "hold the fiber rigid at its initial shape")
    friction: float = _k(0.6, _nonneg, "grain–fiber friction coefficient mu_fiber")
    disk_diameter: float = _k(4.0, _pos, 'D, disk diameter in d (kind = "disk")')

    @property
    def segment_length(self) -> float:
        """l_f = d_f (1 + 1e-3)."""
        return self.diameter * (1 + 1e-3)

    @property
    def n_segments(self) -> int:
        """N_s = round((L_f - d_f) / l_f)."""
        return int(round((self.length - self.diameter) / self.segment_length))

    def _cross_check(self):
        if self.kind == "fiber" and self.n_segments < 1:
            raise ConfigError("fiber.length", f"gives {self.n_segments} segments; need length >= "
                              f"{self.diameter + 0.5 * self.segment_length:g} for at least one "
                              f"segment (diameter {self.diameter:g}), got {_fmt(self.length)}")


@dataclass(frozen=True)
class ContactConfig(_Section):
    _section = "contact"
    young: float = _k(5e7, _pos, "E_c, contact modulus: k_n = 2 E_c r_i r_j / (r_i + r_j)")
    friction: float = _k(0.6, _nonneg, "grain–grain and grain–wall friction coefficient mu")
    tangential_ratio: float = _k(2 / 7, _pos, "k_t / k_n", shown="2/7 ≈ 0.285714")
    damping_ratio: float = _k(0.3, _num(0.0, 1.5, lo_incl=True),
                              "zeta: c_n = 2 zeta sqrt(k_n m_eff) (ignored if gamma is set)")
    gamma: float | None = _k(None, _nonneg_or_unset("use contact.damping_ratio"),
                             "absolute normal damping c_n in m sqrt(g/d); replaces "
                             "damping_ratio (the paper's literal 0.3 is nearly elastic)",
                             shown="unset")
    skin: float = _k(0.2, _num(0.0, 1.0), "Verlet-list skin, in d")

    def _cross_check(self):
        if self.gamma is not None and self.damping_ratio != _default("contact", "damping_ratio"):
            raise ConfigError("contact.gamma", "give either contact.gamma or "
                              "contact.damping_ratio, not both")


@dataclass(frozen=True)
class DragConfig(_Section):
    _section = "drag"
    velocity: float = _k(0.5, _pos, "v, drag velocity of the middle node, in sqrt(g d)")
    distance: float = _k(60.0, _pos, "total drag displacement, in d")
    steady_from: float = _k(40.0, _nonneg, "start of the steady window (displacement, in d)")

    def _cross_check(self):
        if self.steady_from >= self.distance:
            raise ConfigError("drag.steady_from", f"must be < drag.distance = {self.distance:g}, "
                              f"got {_fmt(self.steady_from)}")


@dataclass(frozen=True)
class TimeConfig(_Section):
    _section = "time"
    dt: float | str = _k(2e-6, _dt, 'time step in sqrt(d/g), or "auto" = safety × critical step')
    safety: float = _k(0.1, _num(0.0, 1.0, hi_incl=True), 'fraction of the critical step used '
                       'by dt = "auto"')
    fiber_substeps: int | str = _k(1, _substeps, "steps of the fiber's axial and bending springs within one time "
                                   "step, the contact forces held (its critical step counts that many times); "
                                   '"auto" = the fewest that put them at safety × their critical step')


@dataclass(frozen=True)
class GravityConfig(_Section):
    _section = "gravity"
    g: float = _k(1.0, _pos, "gravity along -y (the unit of acceleration)")


@dataclass(frozen=True)
class OutputConfig(_Section):
    _section = "output"
    sample_every: float = _k(0.05, _pos, "series/fiber sample interval (forces averaged), in d")
    snapshot_every: float = _k(1.0, _pos, "bed snapshot interval, in d of displacement")
    checkpoint_every: float = _k(5.0, _pos, "checkpoint interval, in d of displacement")


@dataclass(frozen=True)
class PrepConfig(_Section):
    _section = "prep"
    deposit: str = _k("gravity", _choice("gravity", "geometric"),
                      "bed deposit: a loose random cloud falling under gravity (the paper's), or "
                      "drop-and-roll placement")
    deposit_friction: float | None = _k(0.1, _nonneg_or_unset("contact.friction"),
                                        "grain friction while the deposit settles (then "
                                        "contact.friction): a lower one packs denser; 0.1 gives "
                                        "the paper's phi = 0.81 under gravity")
    local_damping: float = _k(0.3, _num(0.0, 1.0, lo_incl=True),
                              "Cundall local damping, bed preparation only")
    ke_threshold: float = _k(1e-6, _pos, "relaxed when mean kinetic energy per grain < this (m g d)")
    weight_tolerance: float = _k(0.01, _pos, "relaxed when supports carry the weight within this")
    max_time: float = _k(200.0, _pos, "max simulated time per relaxation phase, in sqrt(d/g)")
    check_every: float = _k(0.5, _pos, "time between relaxation checks, in sqrt(d/g)")


SECTIONS: dict[str, type] = {
    "run": RunConfig, "bed": BedConfig, "fiber": FiberConfig, "contact": ContactConfig,
    "drag": DragConfig, "time": TimeConfig, "gravity": GravityConfig, "output": OutputConfig,
    "prep": PrepConfig,
}


def _fields(section: str) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(SECTIONS[section])}


def _default(section: str, key: str) -> Any:
    return _fields(section)[key].default


def _check_name(section: str, key: str | None = None) -> None:
    """Raise ConfigError for an unknown section or key."""
    if section not in SECTIONS:
        raise ConfigError(section, "unknown section; allowed: " + ", ".join(SECTIONS),
                          label=f"[{section}]")
    if key is not None and key not in _fields(section):
        raise ConfigError(f"{section}.{key}", f"unknown key in section [{section}]; allowed: "
                          + ", ".join(_fields(section)))


# ----------------------------------------------------------------------------- Config
@dataclass(frozen=True)
class Config:
    """The fully resolved configuration (all sections validated, cross-checks done)."""

    run: RunConfig = field(default_factory=RunConfig)
    bed: BedConfig = field(default_factory=BedConfig)
    fiber: FiberConfig = field(default_factory=FiberConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    prep: PrepConfig = field(default_factory=PrepConfig)

    def __post_init__(self):
        f, bed = self.fiber, self.bed
        a = math.radians(f.angle)
        if f.kind == "disk":
            ey = ex = f.disk_diameter / 2
            shape = f"disk_diameter={f.disk_diameter:g}"
        else:
            ey = 0.5 * f.length * abs(math.sin(a)) + 0.5 * f.diameter
            ex = 0.5 * f.length * abs(math.cos(a)) + 0.5 * f.diameter
            shape = f"length={f.length:g}, diameter={f.diameter:g}, angle={f.angle:g}"
        if not (f.depth - ey > 0 and f.depth + ey < bed.height):
            rng = (f"need {ey:g} < depth < {bed.height - ey:g}" if 2 * ey < bed.height else
                   f"no depth fits: its vertical extent {2 * ey:g} is >= bed.height = {bed.height:g}")
            raise ConfigError("fiber.depth", f"the {f.kind} ({shape}) must lie inside the bed "
                              f"(below the surface, above the floor at bed.height = "
                              f"{bed.height:g}): {rng}; got {_fmt(f.depth)}")
        if 2 * ex >= bed.length / 2:
            key = "fiber.disk_diameter" if f.kind == "disk" else "fiber.length"
            raise ConfigError(key, f"the {f.kind} ({shape}) spans {2 * ex:g} along x; it must be "
                              f"< bed.length / 2 = {bed.length / 2:g} (periodic box)")
        if self.output.sample_every > self.drag.distance:
            raise ConfigError("output.sample_every", f"must be <= drag.distance = "
                              f"{self.drag.distance:g}, got {_fmt(self.output.sample_every)}")

    @property
    def out_path(self) -> Path:
        """The HDF5 output path: ``run.out``, or ``<run.name>.h5`` in the current directory."""
        return Path(self.run.out) if self.run.out else Path(f"{self.run.name}.h5")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict ``{section: {key: value}}`` (contact.gamma is None when unset)."""
        return {s: dataclasses.asdict(getattr(self, s)) for s in SECTIONS}

    def differences(self, other: "Config") -> list[str]:
        """The "section.key" names whose values differ from other's, but for run.name, run.out and
        run.device (where a run is and what it is called, not what it computes)."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{s}.{k}" for s in SECTIONS for k in b[s]
                if a[s].get(k) != b[s][k] and f"{s}.{k}" not in ("run.name", "run.out", "run.device")]

    def _explicit(self) -> dict[str, dict[str, Any]]:
        """to_dict() without the unused one of contact.gamma / contact.damping_ratio and without
        keys left unset (None)."""
        d = self.to_dict()
        if self.contact.gamma is not None:
            d["contact"].pop("damping_ratio")
        return {s: {k: v for k, v in keys.items() if v is not None} for s, keys in d.items()}

    def to_toml(self) -> str:
        """The resolved config as TOML text; ``load_config_text(cfg.to_toml()) == cfg``."""
        lines = ["# warpfiber resolved configuration"]
        for s, keys in self._explicit().items():
            lines += ["", f"[{s}]"] + [f"{k} = {_fmt(v)}" for k, v in keys.items()]
        return "\n".join(lines) + "\n"

    def replace(self, **changes: Any) -> "Config":
        """A validated copy with ``{"section.key": value}`` changes (Python values, not text)."""
        items = []
        for name, value in changes.items():
            sec, _, key = name.partition(".")
            if not key or "." in key:
                raise ConfigError(name, "expected a 'section.key' name")
            items.append((sec, key, value, ""))
        return _resolve(self._explicit(), items, "replace()")

    def bed_key(self) -> str:
        """16-hex sha256 of everything a prepared bed depends on (not fiber, drag, output, run.name)."""
        d = self._explicit()
        if d["prep"]["deposit"] == "geometric":  # geometric beds keep the keys they had before the option
            del d["prep"]["deposit"]
        payload = {"version": BED_KEY_VERSION, "bed": d["bed"], "contact": d["contact"],
                   "gravity": d["gravity"], "prep": d["prep"], "seed": self.run.seed,
                   "safety": self.time.safety}  # preparation steps at safety x the grain critical step
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def bed_cache_path(key: str) -> Path:
    """File of the prepared bed with this Config.bed_key(): in $WARPFIBER_CACHE, else
    ~/.cache/warpfiber/beds."""
    root = os.environ.get("WARPFIBER_CACHE") or Path.home() / ".cache" / "warpfiber" / "beds"
    return Path(root) / f"bed-{key}.npz"


# ----------------------------------------------------------------------------- loading
def _resolve(base: dict, items: Sequence[tuple[str, str, Any, str]], where: str) -> Config:
    """Apply (section, key, value, origin) items over a nested dict and build a Config.

    Setting contact.gamma drops a damping_ratio given in ``base`` and vice versa; giving both
    (gamma not None) within ``base`` or within ``items`` is an error naming contact.gamma.
    """
    raw = {s: dict(v) for s, v in base.items()}
    origin: dict[str, str] = {}
    if "gamma" in raw.get("contact", {}) and "damping_ratio" in raw.get("contact", {}):
        raise ConfigError("contact.gamma", f"give either contact.gamma or contact.damping_ratio, "
                          f"not both (in {where})")
    names = {(s, k) for s, k, v, _ in items if not (k == "gamma" and v is None)}
    if {("contact", "gamma"), ("contact", "damping_ratio")} <= names:
        raise ConfigError("contact.gamma", "give either contact.gamma or contact.damping_ratio, "
                          "not both (in the overrides)")
    for sec, key, value, org in items:
        try:
            _check_name(sec, key)
        except ConfigError as e:
            raise e.with_suffix(org) from None
        d = raw.setdefault(sec, {})
        if sec == "contact" and key == "gamma" and value is None:
            d.pop("gamma", None)
            continue
        if sec == "contact" and key in ("gamma", "damping_ratio"):
            d.pop("damping_ratio" if key == "gamma" else "gamma", None)
        d[key] = value
        origin[f"{sec}.{key}"] = org
    sections = {}
    for sec, cls in SECTIONS.items():
        try:
            sections[sec] = cls(**raw.get(sec, {}))
        except ConfigError as e:
            raise e.with_suffix(origin.get(e.key, "")) from None
    return Config(**sections)


def load_config_text(text: str, overrides: Sequence[str] = (), source: str = "<string>") -> Config:
    """Parse TOML text, apply ``section.key=value`` overrides, validate and return a Config."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(source, f"invalid TOML: {e}") from None
    for sec, table in data.items():
        if sec in SECTIONS and not isinstance(table, dict):
            raise ConfigError(sec, f"must be a table [{sec}], got {_fmt(table)}")
        _check_name(sec)
        for key in table:
            _check_name(sec, key)
    items = []
    for s in overrides:
        sec, key, value = parse_override(s)
        items.append((sec, key, value, f" (from override {s!r})"))
    return _resolve(data, items, source)


def load_config(path: str | os.PathLike | None = None, overrides: Sequence[str] = ()) -> Config:
    """Load a TOML config file (None = all defaults) and apply overrides."""
    if path is None:
        return load_config_text("", overrides, "<defaults>")
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(str(path), f"cannot read config file: {e}") from None
    return load_config_text(text, overrides, str(path))


def parse_override(s: str) -> tuple[str, str, object]:
    """``"fiber.eta=1e-2"`` -> ``("fiber", "eta", 0.01)``.

    The value is parsed as a TOML value; text that is not valid TOML is taken as a bare string
    (``run.device=cuda:0``). For string-valued keys the raw text is always kept (``run.name=2024``).
    """
    if not isinstance(s, str) or "=" not in s:
        raise ConfigError(str(s), "malformed override; expected section.key=value")
    name, _, text = s.partition("=")
    name, text = name.strip(), text.strip()
    sec, _, key = name.partition(".")
    if not re.fullmatch(r"[A-Za-z_][\w-]*", sec) or not re.fullmatch(r"[A-Za-z_][\w-]*", key):
        raise ConfigError(name or s, f"malformed override {s!r}; expected section.key=value")
    try:
        _check_name(sec, key)
    except ConfigError as e:
        raise e.with_suffix(f" (from override {s!r})") from None
    try:
        value = tomllib.loads(f"v = {text}")["v"] if "\n" not in text else text
    except tomllib.TOMLDecodeError:
        value = text
    if isinstance(_default(sec, key), str) and not isinstance(value, str):
        value = text
    return sec, key, value


def describe_keys() -> str:
    """A Markdown table of every key: section, key, default, allowed values, meaning."""
    rows = ["| section | key | default | allowed | meaning |", "|---|---|---|---|---|"]
    for sec, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            m = f.metadata
            shown = m["shown"] or _fmt(f.default)
            rows.append(f"| {sec} | `{f.name}` | `{shown}` | {m['check'].allowed} | {m['doc']} |")
    return "\n".join(rows) + "\n"


def config_markdown() -> str:
    """The page docs/config.md: how a config is given, then the key table of :func:`describe_keys`.
    Regenerate it with ``python -m warpfiber.config > docs/config.md`` (a test checks it is current)."""
    return (
        "# Config keys\n\n"
        "<!-- generated by `python -m warpfiber.config > docs/config.md` from the key table in "
        "warpfiber/config.py; do not edit -->\n\n"
        "A config is a TOML file of sections and keys (`configs/*.toml`); every key is optional and "
        "defaults to the paper's reference case. `--set section.key=value` (repeatable) overrides a "
        "key from the command line, the value read as TOML (`--set time.dt=2e-5`, "
        "`--set run.device=cuda:1`). Unknown keys, wrong types and impossible values are refused "
        "before any work starts, naming the key (exit code 2). Units: lengths in grain diameters d, "
        "masses in grain masses m, g = 1, time in sqrt(d/g), forces in m g.\n\n"
        + describe_keys()
    )


if __name__ == "__main__":
    print(config_markdown(), end="")
