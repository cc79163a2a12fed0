"""Which DBC signal carries which canonical signal: the guess behind ``evade profile init --from``.

Every canonical signal of the profile's ``[signals]`` (:data:`evade.schema.CANONICAL_SIGNALS`) is
described by what it measures (a speed, an angle, a rate...), the words English and German
(VW) automotive DBCs use for it (``Radgeschw``/``wheel speed``, ``Lenkwinkel``/``steer angle``,
``Bremsdruck``, ``Gierrate``/``yaw rate``, ``Querbeschleunigung``/``lat accel``...), and where it
sits (wheel FL/FR/RL/RR as VL/VR/HL/HR, an axis x/y/z as longitudinal/lateral/vertical or
roll/pitch/yaw). A DBC signal is a candidate when its name (helped by its message's name and its
comment) says the same and its unit is one of that quantity's units (km/h, m/s, deg, rad, deg/s,
bar, m/s^2, g...; the real DBCs' spellings such as ``°Grad``, ``Grad/sec`` or
``Unit_MeterPerSeconSquar`` included). A signal without a unit is a candidate with a lower score
and its unit is assumed (said so in the skeleton). Unsigned magnitudes of signed quantities get
their sign bit (VW: ``LH3_BLW`` + ``LH3_BLWSign``, ``BR5_Giergeschw`` + ``BR5_Vorzeichen``).

The candidates of a canonical signal are ranked by score; the skeleton takes the best one and
lists the others. Nothing here reads a file: :func:`match_signals` takes loaded cantools
databases by bus (:mod:`evade.formats.profile_skeleton` reads the drive).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Mapping

from evade.schema import CANONICAL_SIGNALS

# quantity -> the profile units (evade.profile.UNIT_TO_SI) it may come in; the first is assumed
# when the DBC gives no unit
QUANTITY_UNITS: dict[str, tuple[str, ...]] = {
    "speed": ("km/h", "m/s"), "angle": ("deg", "rad"), "rate": ("deg/s", "rad/s"),
    "accel": ("m/s^2", "g"), "pressure": ("bar", "Pa"), "flag": ("1",),
}

# DBC unit spellings (lower case, mis-encoded degree signs removed) -> (profile unit, factor to it)
_UNIT_ALIASES: dict[str, tuple[str, float]] = {
    **{u: ("km/h", 1.0) for u in ("km/h", "kmh", "kph", "km/std", "unit_kilometerperhour", "kilometer/h")},
    **{u: ("m/s", 1.0) for u in ("m/s", "mps", "m/sec", "unit_meterpersecond", "unit_meterperseconds")},
    **{u: ("deg", 1.0) for u in ("deg", "°", "grad", "°grad", "degree", "degrees", "unit_degreeofarc",
                                 "unit_degree")},
    **{u: ("rad", 1.0) for u in ("rad", "radian", "radians", "unit_radian")},
    **{u: ("deg/s", 1.0) for u in ("deg/s", "°/s", "grad/s", "grad/sec", "°grad/s", "deg/sec", "dps", "°/sec",
                                   "degree/s", "degrees/s", "unit_degreeofarcpersecond", "unit_degreepersecond")},
    **{u: ("rad/s", 1.0) for u in ("rad/s", "rad/sec", "unit_radianpersecond")},
    **{u: ("m/s^2", 1.0) for u in ("m/s^2", "m/s2", "m/s²", "m/s/s", "m/s**2", "mps2", "m/(s*s)",
                                   "unit_meterperseconsquar", "unit_meterpersecondsquare",
                                   "unit_meterpersecondsquared")},
    **{u: ("g", 1.0) for u in ("g", "unit_gravity")},
    **{u: ("bar", 1.0) for u in ("bar", "unit_bar")},
    "mbar": ("bar", 1e-3),
    "pa": ("Pa", 1.0), "kpa": ("Pa", 1e3), "mpa": ("Pa", 1e6),
    **{u: ("1", 1.0) for u in ("", "1", "-", "bool", "boolean", "on/off", "flag")},
}

# words that make a signal something else than the value itself
_META_WORDS = frozenset({"sign", "sgn", "vorzeichen", "vz", "valid", "gueltig", "status", "sta", "qual",
                         "qualifier", "counter", "zaehler", "crc", "checksum", "checksumme", "chksum", "timer",
                         "err", "error", "fehler", "fault", "init", "initquelle", "frei", "reserved", "dummy",
                         "offset", "calib", "kalibrierung", "quality", "flag", "flags", "active", "aktiv", "id",
                         "kodier", "coding", "code", "mode", "modus", "typ", "type"})
_REF_WORDS = frozenset({"ref", "soll", "cmd", "command", "target", "demand", "demanded", "request", "req",
                        "desired", "setpoint", "anf", "anforderung", "vorgabe"})
_SIGN_WORDS = frozenset({"sign", "sgn", "vorzeichen", "vz"})


@dataclass(frozen=True)
class Canonical:
    """What a canonical signal is, for matching: its quantity, the words naming it (substrings of
    the compact name of five letters or more, or whole tokens), where it sits, and whether it
    takes a sign (an unsigned DBC magnitude of it needs a sign bit)."""

    name: str
    quantity: str
    words: tuple[str, ...]            # compact substrings (>= 5 letters) naming it
    tokens: tuple[str, ...] = ()      # whole tokens naming it (short abbreviations)
    where: str = ""                   # "fl" | "fr" | "rl" | "rr" | "x" | "y" | "z" | "" (any)
    signed: bool = True
    reference: bool = False           # a command (ref/soll/target...) rather than a measurement
    context: tuple[str, ...] = ()     # a word that must appear in the message, signal or comment


_WHEEL = ("radgeschw", "raddrehz", "wheelspeed", "wheelspd", "whlspd", "whlspeed", "wheelvel", "whlvel",
          "radspeed", "wheelrot")
_STEER = ("lenkwinkel", "lenkradwinkel", "steerangle", "steeringangle", "steerwheelangle", "steeringwheelangle",
          "strwhlang", "steerang", "strang", "handwheelangle", "radeinschlag", "roadwheelangle")
_STEER_TOKENS = ("lrw", "blw", "sas")
_ACCEL = ("beschl", "accel", "acceleration")
_ACCEL_TOKENS = ("acc", "acl", "accl", "f", "force")
_RATE = ("drehrate", "angrate", "angularrate", "angularvelocity", "gyro", "omega")
_RATE_TOKENS = ("rate", "w", "gyr", "rot")

CANONICALS: tuple[Canonical, ...] = (
    *(Canonical(f"wheel_speed_{p}", "speed", _WHEEL, where=p, signed=False) for p in ("fl", "fr", "rl", "rr")),
    Canonical("steer_angle", "angle", _STEER, _STEER_TOKENS),
    Canonical("brake_pressure", "pressure", ("bremsdruck", "brakepress", "brkpress", "brkpres", "brakepres",
                                            "hauptzylinderdruck", "mastercylpress", "mcpress", "hzdruck"),
              signed=False),
    Canonical("imu_f_x", "accel", ("laengsbeschl", "langsbeschl", "longaccel", "longitudinalaccel", "lonaccel",
                                   "longacc", "lonacc") + _ACCEL, ("ax",) + _ACCEL_TOKENS, where="x"),
    Canonical("imu_f_y", "accel", ("querbeschl", "lataccel", "lateralaccel", "latacc") + _ACCEL,
              ("ay",) + _ACCEL_TOKENS, where="y"),
    Canonical("imu_f_z", "accel", ("vertaccel", "verticalaccel", "vertikalbeschl") + _ACCEL,
              ("az",) + _ACCEL_TOKENS, where="z"),
    Canonical("imu_w_x", "rate", ("rollrate", "wankrate", "wankgeschw", "rollgeschw", "rollvel") + _RATE,
              ("wx", "p") + _RATE_TOKENS, where="x"),
    Canonical("imu_w_y", "rate", ("pitchrate", "nickrate", "nickgeschw", "pitchvel") + _RATE,
              ("wy", "q") + _RATE_TOKENS, where="y"),
    Canonical("imu_w_z", "rate", ("yawrate", "gierrate", "giergeschw", "yawvel", "yawspeed") + _RATE,
              ("wz", "r", "yaw", "gier") + _RATE_TOKENS, where="z"),
    Canonical("steer_angle_ref", "angle", _STEER + ("wheelangle", "radwinkel"), _STEER_TOKENS + ("delta",),
              reference=True),
    Canonical("accel_ref", "accel", _ACCEL + ("decel", "verzoeg"), _ACCEL_TOKENS + ("ax",), reference=True),
    Canonical("maneuver_active", "flag", ("maneuver", "manoeuvre", "manover", "manoever", "evasion",
                                          "ausweich"), signed=False),
    Canonical("correvit_v_long", "speed", ("vlong", "vellong", "longvel", "speedlong", "vlaengs", "vlon"),
              ("vx", "vl", "long", "lon", "laengs"), where="x", context=("correvit", "kistler", "sfii", "optical")),
    Canonical("correvit_v_lat", "speed", ("vlat", "vellat", "latvel", "speedlat", "vquer"),
              ("vy", "vq", "lat", "quer", "trans"), where="y", context=("correvit", "kistler", "sfii", "optical")),
)
assert {c.name for c in CANONICALS} == set(CANONICAL_SIGNALS)

# where -> words/tokens that say it (wheel positions in English and German, axes)
_WHEEL_POS: dict[str, tuple[tuple[str, ...], ...]] = {
    "fl": (("fl",), ("vl",), ("lf",), ("front", "left"), ("vorne", "links"), ("v", "l")),
    "fr": (("fr",), ("vr",), ("rf",), ("front", "right"), ("vorne", "rechts"), ("v", "r")),
    "rl": (("rl",), ("hl",), ("lr",), ("rear", "left"), ("hinten", "links"), ("h", "l")),
    "rr": (("rr",), ("hr",), ("rear", "right"), ("hinten", "rechts"), ("h", "r")),
}
_AXIS_WORDS: dict[str, tuple[str, ...]] = {
    "x": ("x", "long", "lon", "longitudinal", "laengs", "langs", "laengsbeschl", "roll", "wank"),
    "y": ("y", "lat", "lateral", "quer", "querbeschl", "querbeschleunigung", "pitch", "nick"),
    "z": ("z", "vert", "vertical", "vertikal", "yaw", "gier", "giergeschw", "gierrate"),
}
# words that name an axis of the other two (a y-word in an imu_f_x candidate rules it out)
_NAMES_AXIS = {"long": "x", "lon": "x", "longitudinal": "x", "laengs": "x", "langs": "x", "roll": "x",
               "wank": "x", "lat": "y", "lateral": "y", "quer": "y", "pitch": "y", "nick": "y", "vert": "z",
               "vertical": "z", "vertikal": "z", "yaw": "z", "gier": "z"}


def tokens(name: str) -> list[str]:
    """A DBC name in lower-case words: ``LH3_BLWSign`` -> lh, 3, blw, sign; ``Radgeschw__VL_4_1``
    -> radgeschw, vl, 4, 1; ``WheelSpeedFL`` -> wheel, speed, fl; umlauts as ae/oe/ue."""
    name = (name.replace("ä", "ae").replace("ö", "oe").replace("ü", "ue").replace("Ä", "Ae").replace("Ö", "Oe")
            .replace("Ü", "Ue").replace("ß", "ss"))
    return [w.lower() for w in re.findall(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+", name)]


def normalise_unit(unit: str | None) -> tuple[str, float] | None:
    """A DBC unit -> (profile unit, factor into it); ``("1", 1.0)`` for none; None if unknown."""
    u = (unit or "").strip().lower().replace("â", "").replace("\u00c2", "").replace(" ", "")
    u = u.replace("sek", "s").replace("seconds", "s").replace("second", "s")
    return _UNIT_ALIASES.get(u)


@dataclass(frozen=True)
class SignalMatch:
    """A DBC signal guessed to carry a canonical signal."""

    canonical: str
    bus: str
    message: str
    signal: str
    unit: str                   # the profile unit ([signals.X].unit)
    score: float
    factor: float = 1.0         # into the profile unit (kPa -> Pa: 1000), before any REQUIRED factor
    sign_signal: str = ""       # VW-style sign bit of an unsigned magnitude
    unit_assumed: bool = False  # the DBC gives no unit: `unit` is the quantity's usual one
    dbc_unit: str = ""
    notes: tuple[str, ...] = ()  # what the skeleton should say about it (multiplexed, a sign bit not used...)

    @property
    def where(self) -> str:
        return f"{self.bus}: {self.message}.{self.signal}"


def _has_position(toks: list[str], where: str) -> bool:
    present = set(toks)
    return any(all(w in present for w in combo) for combo in _WHEEL_POS[where])


def _other_position(toks: list[str], where: str) -> bool:
    return any(_has_position(toks, p) for p in _WHEEL_POS if p != where)


def _axis_of(toks: list[str], compact: str) -> set[str]:
    """The axes a name speaks of: tokens x/y/z (also fused, as in ``accelx`` or ``ay``) or words."""
    axes = {_NAMES_AXIS[t] for t in toks if t in _NAMES_AXIS}
    axes |= {t for t in toks if t in ("x", "y", "z")}
    axes |= {t[-1] for t in toks if len(t) in (2, 3) and t[-1] in "xyz" and t[:-1] in ("a", "w", "f", "g", "v", "ac", "om")}
    for word, axis in (("querbeschl", "y"), ("laengsbeschl", "x"), ("langsbeschl", "x"), ("giergeschw", "z"),
                       ("gierrate", "z"), ("yawrate", "z"), ("rollrate", "x"), ("pitchrate", "y"),
                       ("wankrate", "x"), ("nickrate", "y")):
        if word in compact:
            axes.add(axis)
    m = re.search(r"(accel|acc|rate|gyro|omega|beschl)_?([xyz])$", compact)
    if m:
        axes.add(m.group(2))
    return axes


def _name_score(canon: Canonical, toks: list[str], compact: str) -> float:
    """How strongly a name (its tokens, its compact form) names ``canon``: 0 = not at all."""
    score = 0.0
    if any(w in compact for w in canon.words):
        score = 10.0
    elif any(t in canon.tokens for t in toks):
        score = 7.0
    return score


@dataclass(frozen=True)
class _Signal:
    """A DBC signal as the matcher sees it."""

    bus: str
    message: Any
    signal: Any


def _candidate(canon: Canonical, s: _Signal) -> SignalMatch | None:
    """``s`` as a candidate of ``canon`` with its score, or None."""
    sig, msg = s.signal, s.message
    toks = tokens(sig.name)
    compact = "".join(toks)
    msg_toks = tokens(msg.name)
    com_toks = tokens(_comment(sig))
    meta = [t for t in toks if t in _META_WORDS]
    if canon.quantity != "flag" and (meta or sig.length <= 2):
        return None
    if canon.quantity == "flag" and [t for t in toks if t in _META_WORDS - {"active", "aktiv", "flag", "flags"}]:
        return None
    is_ref = bool(set(toks) & _REF_WORDS)
    if is_ref != canon.reference:
        return None
    if canon.context and not any(c in "".join(msg_toks + toks + com_toks) for c in canon.context):
        return None
    score = _name_score(canon, toks, compact)
    if score == 0.0:
        # the message or the comment names it (Lenkhilfe_3.LH3_BLW "EPS bevel angle")
        ctx = _name_score(canon, com_toks, "".join(com_toks)) or _name_score(canon, msg_toks, "".join(msg_toks))
        known_unit = normalise_unit(sig.unit)
        if ctx == 0.0 or canon.where or known_unit is None or known_unit[0] not in QUANTITY_UNITS[canon.quantity] \
                or not (sig.unit or "").strip():
            return None      # a context-only match needs the DBC's unit to agree
        score = 3.0
    elif _name_score(canon, com_toks, "".join(com_toks)):
        score += 2.0
    if canon.where in _WHEEL_POS:
        if not _has_position(toks, canon.where) or _other_position(toks, canon.where):
            return None
    elif canon.where:
        axes = _axis_of(toks, compact) or _axis_of(com_toks, "".join(com_toks))
        if axes != {canon.where}:
            return None
    unit = normalise_unit(sig.unit)
    notes: list[str] = []
    assumed = False
    if unit is None or unit[0] not in QUANTITY_UNITS[canon.quantity]:
        if (sig.unit or "").strip() and not (canon.quantity == "flag"):
            return None            # a unit of another quantity (U/sec, %, tics, deg/s for an angle)
        if canon.quantity == "flag":
            if sig.length > 2 and unit is None:
                return None
            unit = ("1", 1.0)
        else:
            unit = (QUANTITY_UNITS[canon.quantity][0], 1.0)
            assumed = True
            score -= 2.0
            notes.append(f"the DBC gives no unit: assumed {unit[0]}")
    else:
        score += 3.0
    if canon.quantity in ("accel", "rate") and not canon.reference:
        if "imu" in s.bus.lower() or "imu" in msg.name.lower():
            score += 4.0   # a dedicated IMU before the ESP's signals
    if sig.multiplexer_ids:
        notes.append(f"multiplexed (sent when the multiplexer is {', '.join(str(i) for i in sig.multiplexer_ids)})")
        score -= 0.5
    return SignalMatch(canon.name, s.bus, msg.name, sig.name, unit[0], score, factor=unit[1],
                       unit_assumed=assumed, dbc_unit=(sig.unit or ""), notes=tuple(notes))


def sign_bit_of(message: Any, signal: Any) -> str:
    """The 1-bit signal of ``message`` that carries the sign of ``signal`` (VW: ``LH3_BLWSign`` of
    ``LH3_BLW``, ``LW1_LRW_Sign`` of ``LW1_LRW``, the generic ``BR5_Vorzeichen`` of
    ``BR5_Giergeschw`` beside ``BR5_Sign_Druck`` of ``BR5_Bremsdruck``); "" when none does."""
    own = tokens(signal.name)
    candidates = [s for s in message.signals if s.length == 1 and s.name != signal.name
                  and set(tokens(s.name)) & _SIGN_WORDS]
    for s in candidates:   # the magnitude's own name with a sign word
        rest = [t for t in tokens(s.name) if t not in _SIGN_WORDS]
        if rest == own or s.name.lower().startswith(signal.name.lower()):
            return s.name
    others = [o.name.lower() for o in message.signals if o.name != signal.name]
    for s in candidates:   # the comment says whose sign it is
        if _comment(s) and signal.name.lower() in _comment(s).lower():
            return s.name
    generic = []
    for s in candidates:   # a shared word ("Sign_Druck" of "Bremsdruck"), else a bare sign word
        rest = [t for t in _after_common(tokens(s.name), own) if t not in _SIGN_WORDS]
        if any(len(r) >= 3 and r in "".join(own) for r in rest):
            return s.name
        names_other = any(o in _comment(s).lower() for o in others if o != s.name.lower())
        if not rest and not names_other:
            generic.append(s.name)
    return generic[0] if len(generic) == 1 else ""


def _comment(signal: Any) -> str:
    return signal.comment if isinstance(signal.comment, str) else ""


def _after_common(toks: list[str], own: list[str]) -> list[str]:
    """``toks`` without the leading tokens it shares with ``own`` (the message prefix, VW ``br 5``)."""
    i = 0
    while i < min(len(toks), len(own)) and toks[i] == own[i]:
        i += 1
    return toks[i:]


def _with_sign(m: SignalMatch, canon: Canonical, message: Any, signal: Any) -> SignalMatch:
    """The match with its sign bit (signed quantities whose DBC signal is an unsigned magnitude),
    or with a note when the quantity is a magnitude by nature (wheel speed, brake pressure)."""
    if signal.is_signed or (signal.offset or 0) < 0 or canon.quantity == "flag":
        return m
    bit = sign_bit_of(message, signal)
    if not bit:
        return m
    if canon.signed:
        return SignalMatch(**{**m.__dict__, "sign_signal": bit})
    note = f"{bit} may be its sign bit; not used (a {canon.quantity} magnitude); add sign_signal = \"{bit}\" if needed"
    return SignalMatch(**{**m.__dict__, "notes": m.notes + (note,)})


def match_signals(dbcs: Mapping[str, Any]) -> dict[str, list[SignalMatch]]:
    """canonical signal -> its candidates on the buses' DBCs (``{bus: cantools Database}``), best
    first (ties: bus, message, signal name order). Canonical signals without a candidate are absent."""
    signals = [_Signal(bus, msg, sig) for bus, db in sorted(dbcs.items()) for msg in db.messages
               for sig in msg.signals]
    out: dict[str, list[SignalMatch]] = {}
    for canon in CANONICALS:
        found = []
        for s in signals:
            m = _candidate(canon, s)
            if m is not None:
                found.append(_with_sign(m, canon, s.message, s.signal))
        if found:
            out[canon.name] = sorted(found, key=lambda m: (-m.score, m.bus, m.message, m.signal))
    return out


def best_matches(matches: Mapping[str, list[SignalMatch]]) -> dict[str, SignalMatch]:
    """The best candidate of each canonical signal; one DBC signal is given to one canonical signal
    only (the one it matches best), the next candidate taken by the others."""
    taken: dict[tuple[str, str, str], str] = {}
    out: dict[str, SignalMatch] = {}
    order = sorted(matches, key=lambda c: -matches[c][0].score)
    for canon in order:
        for m in matches[canon]:
            key = (m.bus, m.message, m.signal)
            if key not in taken:
                taken[key] = canon
                out[canon] = m
                break
    return {c: out[c] for c in CANONICAL_SIGNALS if c in out}
