"""The vehicle profile: one validated parameter set for decoding, estimation and control.

A profile is a TOML document with the sections of DRIVE-FORMAT.md. The defaults are the thesis'
tables (B.1, B.2, C.1, C.2, D.1, D.2, E.1, 6.1, 6.2) and live in ``evade/defaults/<section>.toml``,
one file per section, each key documented by the comment above it (unit in brackets). The defaults
are also the schema: a key that is not in them is an error with a did-you-mean, a value of the
wrong type is an error naming the key and the expected type, and ``# one of: a | b`` in a key's
comment restricts a string to those choices.

Loading order (later wins): built-in defaults, the drive's ``profile.toml`` attachment, ``--profile``
files/overlays, ``--set section.key=value`` options.

Noise convention: like the thesis, discrete process noise is ``Q_k = Q / T_s`` (3.38, 4.37, 5.87);
the standard deviations in the tables are given so that this convention reproduces them.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import tomli_w

from evade.errors import ProfileError
from evade.schema import CANONICAL_SIGNALS

SECTIONS = (
    "vehicle", "tyre", "mounting", "signals", "time", "nav", "vse", "disturbance",
    "path", "mpc", "speed_profile", "replay",
)

# Sub-schema of one [signals.<canonical>] entry: key -> (type, default, doc)
SIGNAL_KEYS: dict[str, tuple[type | tuple[type, ...], Any, str]] = {
    "bus": (str, None, "CAN bus (channel /can/<bus>, DBC <bus>.dbc)"),
    "message": (str, None, "DBC message name"),
    "signal": (str, None, "DBC signal name (physical value after the DBC's scale and offset)"),
    "unit": (str, None, "unit of the DBC signal, converted to SI: one of " + ", ".join(sorted([
        "m/s", "km/h", "rad", "deg", "rad/s", "deg/s", "m/s^2", "g", "Pa", "bar", "1"]))),
    "factor": ((int, float), 1.0, "extra gain applied before unit conversion, e.g. -1 to flip an axis [-]"),
    "offset": ((int, float), 0.0, "extra offset added after the factor, in the signal's unit"),
    "sign_signal": (str, "", "signal carrying the sign (1 = negative) of an unsigned magnitude, VW style"),
    "lut_in": (list, [], "lookup table input, in SI of the signal (e.g. EPS bevel angle [rad])"),
    "lut_out": (list, [], "lookup table output, in SI of the canonical signal (e.g. wheel angle [rad])"),
}

UNIT_TO_SI: dict[str, float] = {
    "m/s": 1.0, "km/h": 1.0 / 3.6, "rad": 1.0, "deg": 3.141592653589793 / 180.0, "rad/s": 1.0,
    "deg/s": 3.141592653589793 / 180.0, "m/s^2": 1.0, "g": 9.80665, "Pa": 1.0, "bar": 1.0e5, "1": 1.0,
}


@dataclass(frozen=True)
class KeyDoc:
    doc: str
    choices: tuple[str, ...] = ()


def _defaults_text(section: str) -> str:
    return resources.files("evade").joinpath("defaults", f"{section}.toml").read_text(encoding="utf-8")


_KEY_LINE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=")
_TABLE_LINE = re.compile(r"^\s*\[([A-Za-z0-9_.]+)\]\s*(#.*)?$")
_CHOICES = re.compile(r"one of:\s*([A-Za-z0-9_|\s-]+)")


def key_docs() -> dict[str, KeyDoc]:
    """Dotted key -> its documentation, parsed from the comments of the defaults files."""
    docs: dict[str, KeyDoc] = {}
    for section in SECTIONS:
        table = section
        pending: list[str] = []
        for line in _defaults_text(section).splitlines():
            stripped = line.strip()
            if stripped.startswith("#"):
                pending.append(stripped.lstrip("#").strip())
                continue
            m = _TABLE_LINE.match(line)
            if m:
                table = m.group(1)
                pending = []
                continue
            m = _KEY_LINE.match(line)
            if m:
                inline = line.split("#", 1)[1].strip() if "#" in line.split("=", 1)[1] else ""
                text = " ".join(pending + ([inline] if inline else [])).strip()
                cm = _CHOICES.search(text)
                choices = tuple(c.strip() for c in cm.group(1).split("|") if c.strip()) if cm else ()
                docs[f"{table}.{m.group(1)}"] = KeyDoc(text, choices)
            pending = []
    return docs


def default_data() -> dict[str, Any]:
    """The built-in defaults as one nested dict (a fresh copy)."""
    data: dict[str, Any] = {}
    for section in SECTIONS:
        doc = tomllib.loads(_defaults_text(section))
        data.update(doc if section in doc else {section: doc})
    for section in SECTIONS:
        data.setdefault(section, {})
    data["signals"] = {n: _validate_signal(n, e, "evade/defaults/signals.toml") for n, e in data["signals"].items()}
    return data


def defaults_toml() -> str:
    """The commented defaults, as ``evade profile init`` writes them."""
    parts = ["# evade vehicle profile. Every key is optional: what you leave out keeps its default.\n"
             "# Units are in brackets; Q_k = Q/T_s as in the thesis (3.38, 4.37, 5.87).\n"]
    for section in SECTIONS:
        parts.append(_defaults_text(section).rstrip() + "\n")
    return "\n".join(parts)


def deep_merge(base: dict[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in overlay.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(v), type(v).__name__)


def _suggest(key: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _validate_signal(name: str, entry: Any, where: str) -> dict[str, Any]:
    if name not in CANONICAL_SIGNALS:
        raise ProfileError(f"{where}: [signals.{name}] is not a canonical signal"
                           f"{_suggest(name, CANONICAL_SIGNALS)}; expected one of {', '.join(CANONICAL_SIGNALS)}")
    if not isinstance(entry, Mapping):
        raise ProfileError(f"{where}: signals.{name} must be a table with bus, message, signal, unit")
    out: dict[str, Any] = {}
    for k, v in entry.items():
        if k not in SIGNAL_KEYS:
            raise ProfileError(f"{where}: unknown key 'signals.{name}.{k}'{_suggest(k, SIGNAL_KEYS)}")
        typ = SIGNAL_KEYS[k][0]
        if isinstance(v, bool) or not isinstance(v, typ):
            raise ProfileError(f"{where}: signals.{name}.{k} = {v!r} must be {_type_name(SIGNAL_KEYS[k][1] or '')}")
        out[k] = float(v) if typ == (int, float) else v
    for k in ("bus", "message", "signal", "unit"):
        if k not in out:
            raise ProfileError(f"{where}: signals.{name} lacks '{k}' ({SIGNAL_KEYS[k][2]})")
    if out["unit"] not in UNIT_TO_SI:
        raise ProfileError(f"{where}: signals.{name}.unit = '{out['unit']}' is not one of {', '.join(UNIT_TO_SI)}"
                           f"{_suggest(out['unit'], UNIT_TO_SI)}")
    lut_in, lut_out = out.get("lut_in", []), out.get("lut_out", [])
    if len(lut_in) != len(lut_out) or (lut_in and len(lut_in) < 2):
        raise ProfileError(f"{where}: signals.{name}.lut_in and lut_out must have the same length >= 2")
    if lut_in and any(b <= a for a, b in zip(lut_in, lut_in[1:])):
        raise ProfileError(f"{where}: signals.{name}.lut_in must be strictly increasing")
    for k, (_, default, _) in SIGNAL_KEYS.items():
        if default is not None:
            out.setdefault(k, default)
    return out


def _validate(doc: Mapping[str, Any], schema: Mapping[str, Any], docs: Mapping[str, KeyDoc],
              where: str, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in doc.items():
        dotted = f"{prefix}{key}"
        if prefix == "" and key == "signals":
            if not isinstance(value, Mapping):
                raise ProfileError(f"{where}: [signals] must be a table")
            out["signals"] = {n: _validate_signal(n, e, where) for n, e in value.items()}
            continue
        if key not in schema:
            raise ProfileError(f"{where}: unknown key '{dotted}'{_suggest(key, schema)}"
                               + (f"; known keys in [{prefix[:-1]}]: {', '.join(schema)}" if prefix else ""))
        ref = schema[key]
        if isinstance(ref, dict):
            if not isinstance(value, Mapping):
                raise ProfileError(f"{where}: '{dotted}' must be a table, got {_type_name(value)}")
            out[key] = _validate(value, ref, docs, where, dotted + ".")
            continue
        if isinstance(ref, bool):
            ok = isinstance(value, bool)
        elif isinstance(ref, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif isinstance(ref, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(ref, list):
            ok = isinstance(value, list)
            if ok and ref and all(isinstance(x, (int, float)) for x in ref):
                ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
                value = [float(x) for x in value] if ok and any(isinstance(x, float) for x in ref) else value
        else:
            ok = isinstance(value, type(ref))
        if not ok:
            raise ProfileError(f"{where}: '{dotted}' = {value!r} must be {_type_name(ref)}"
                               f" like the default {ref!r}")
        choices = docs.get(dotted, KeyDoc("")).choices
        if choices and isinstance(value, str) and value not in choices:
            raise ProfileError(f"{where}: '{dotted}' = '{value}' must be one of {', '.join(choices)}"
                               f"{_suggest(value, choices)}")
        out[key] = value
    return out


def parse_set(assignment: str) -> dict[str, Any]:
    """``section.key=value`` (value in TOML syntax; bare words are strings) -> nested overlay."""
    if "=" not in assignment:
        raise ProfileError(f"--set {assignment!r}: expected SECTION.KEY=VALUE, e.g. nav.delay_mode=reprocess")
    key, raw = assignment.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ProfileError(f"--set {assignment!r}: key must be SECTION.KEY, e.g. vse.adaptive=false")
    overlay: dict[str, Any] = {parts[-1]: value}
    for p in reversed(parts[:-1]):
        overlay = {p: overlay}
    return overlay


@dataclass(frozen=True)
class Profile:
    """The effective parameter set. ``profile["nav"]["sigma_pos_m"]`` or ``profile.get("nav.x")``."""

    data: dict[str, Any]
    sources: tuple[str, ...] = field(default=("defaults",))

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.data[section]

    def get(self, dotted: str) -> Any:
        node: Any = self.data
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise ProfileError(f"profile has no key '{dotted}'")
            node = node[part]
        return node

    def overlay(self, doc: Mapping[str, Any], source: str) -> "Profile":
        """A new profile with ``doc`` validated and merged on top. A ``[signals.X]`` entry that
        names only some keys (e.g. ``signal``) keeps the others from the entry it overrides."""
        if isinstance(doc.get("signals"), Mapping):
            doc = dict(doc)
            doc["signals"] = {n: ({**self.data["signals"].get(n, {}), **e} if isinstance(e, Mapping) else e)
                              for n, e in doc["signals"].items()}
        valid = _validate(doc, default_data(), key_docs(), source)
        return Profile(deep_merge(self.data, valid), self.sources + (source,))

    def with_set(self, assignments: Iterable[str]) -> "Profile":
        prof = self
        for a in assignments:
            prof = prof.overlay(parse_set(a), f"--set {a}")
        return prof

    def to_toml(self) -> str:
        return tomli_w.dumps(self.data)

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()[:16]


def defaults() -> Profile:
    return Profile(default_data())


def load_toml_text(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{source}: not valid TOML: {exc}") from None


def load_profile(paths: Iterable[str | Path] = (), *, attachment: str | None = None,
                 sets: Iterable[str] = ()) -> Profile:
    """Defaults, then the drive's attachment, then each file in ``paths``, then ``--set`` items."""
    prof = defaults()
    if attachment is not None:
        prof = prof.overlay(load_toml_text(attachment, "profile.toml attachment"), "profile.toml attachment")
    for p in paths:
        path = Path(p)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ProfileError(f"{path}: cannot read profile: {exc.strerror}") from None
        prof = prof.overlay(load_toml_text(text, str(path)), str(path))
    return prof.with_set(sets)
