"""The ``sensing`` of an evaluation or a policy file as JSON and as ``KEY=VALUE`` text.

A :class:`~auvform_env.sensing.SensingSpec` is written to a policy file as :func:`to_json` (``dataclasses.asdict``:
``{"mode": ..., "scanner": {...}, "acoustic": {..., "burst": None or {...}}}``) and read back by :func:`from_json`
(which also takes a bare mode string: files without a record mean ``"ideal"``). Evaluation rows record the mode
and :func:`options_text`, the parameters of the *active* sensors that differ from their defaults, in the syntax of
``auvform evaluate --sensing-option KEY=VALUE`` (:func:`parse_options`), so a row's text can be passed back:

    KEY   scanner.FIELD       a :class:`~auvform_env.sensing.ScannerParams` field (not n_neighbours: --n-neighbours)
          acoustic.FIELD      an :class:`~auvform_env.sensing.AcousticParams` field; acoustic.burst=true|false
          acoustic.burst.F    a :class:`~auvform_env.sensing.GilbertElliott` field (a bursty channel)
    VALUE a number (SI units: m, rad, s, Hz, probabilities), or true/false for acoustic.burst

Two specs are :func:`same` when their modes are equal and the parameters of the sensors that mode uses are equal
(the scanner's neighbour count aside: it is the observation layout's, checked with the layout).
"""

from __future__ import annotations

import dataclasses
import math

SECTIONS = {"scanner": "scanner", "acoustic": "acoustic"}  # KEY prefix -> SensingSpec field
_ACTIVE = {"scanner": "scanner_on", "acoustic": "acoustic_on"}
_MODES_WITH = {"scanner": "scanner or scanner+acoustic", "acoustic": "acoustic or scanner+acoustic"}
_WHAT = {"scanner": "scanner", "acoustic": "acoustic link"}


def spec_of(value):
    """A SensingSpec from a mode string, a dict or a SensingSpec (:meth:`SensingSpec.from_options`)."""
    from auvform_env.sensing import SensingSpec

    return SensingSpec.from_options(value)


def to_json(spec) -> dict:
    """The JSON-able record of ``spec`` (``dataclasses.asdict``; ``burst`` None or a dict)."""
    return dataclasses.asdict(spec_of(spec))


def from_json(value, where: str = "sensing"):
    """A SensingSpec from :func:`to_json`'s record or a mode string; ValueError (one line) naming ``where``."""
    from auvform_env.sensing import MODES

    if not isinstance(value, (str, dict)):
        raise ValueError(f"{where} must be one of {list(MODES)} or a JSON object of SensingSpec fields, got {value!r}")
    try:
        return spec_of(value)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {' '.join(str(exc).split())}") from None


def _active(spec, section: str) -> bool:
    return bool(getattr(spec, _ACTIVE[section]))


def _key(spec) -> tuple:
    """What a controller can tell apart: the mode and the parameters of the sensors it uses."""
    sc = dataclasses.replace(spec.scanner, n_neighbours=0) if spec.scanner_on else None
    return spec.mode, sc, spec.acoustic if spec.acoustic_on else None


def same(a, b) -> bool:
    """``a`` and ``b`` give the same sensing (mode and the used sensors' parameters; see the module docstring)."""
    return _key(spec_of(a)) == _key(spec_of(b))


def non_default(spec) -> dict:
    """``{KEY: value}`` of the active sensors' parameters that differ from their defaults (module docstring)."""
    from auvform_env.sensing import GilbertElliott

    spec = spec_of(spec)
    out = {}
    for section, attr in SECTIONS.items():
        if not _active(spec, section):
            continue
        rec = getattr(spec, attr)
        default = type(rec)()
        for f in dataclasses.fields(rec):
            if f.name == "n_neighbours" or f.name == "burst":
                continue
            v, d = getattr(rec, f.name), getattr(default, f.name)
            if v != d:
                out[f"{section}.{f.name}"] = v
        if section == "acoustic" and rec.burst is not None:
            ge = GilbertElliott()
            diff = {f"acoustic.burst.{f.name}": getattr(rec.burst, f.name) for f in dataclasses.fields(ge)
                    if getattr(rec.burst, f.name) != getattr(ge, f.name)}  # fmt: skip
            out.update(diff or {"acoustic.burst": True})
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(float(v)) if isinstance(v, float) else str(v)  # repr: exact round trip (loss == burst mean)


def options_text(spec) -> str:
    """:func:`non_default` as ``KEY=VALUE;KEY=VALUE`` ("" when every used parameter is the default)."""
    return ";".join(f"{k}={_fmt(v)}" for k, v in non_default(spec).items())


def describe(spec) -> str:
    """``mode`` or ``mode (KEY=VALUE;...)``."""
    spec = spec_of(spec)
    text = options_text(spec)
    return spec.mode + (f" ({text})" if text else "")


def _fields(cls) -> list:
    return [f.name for f in dataclasses.fields(cls)]


def parse_options(mode: str, items, flag: str = "--sensing-option") -> dict:
    """``{"mode": mode, "scanner": {...}, "acoustic": {...}}`` from ``KEY=VALUE`` strings (module docstring),
    validated by building the SensingSpec; every refusal is a one-line ValueError naming ``flag`` and the key."""
    from auvform_env.sensing import MODES, AcousticParams, GilbertElliott, ScannerParams, SensingSpec

    if mode not in MODES:
        raise ValueError(f"--sensing must be one of {', '.join(MODES)}, got {mode!r}")
    probe = SensingSpec(mode=mode)
    parts = {"scanner": {}, "acoustic": {}}
    seen = set()
    allowed = {"scanner": [k for k in _fields(ScannerParams) if k != "n_neighbours"],
               "acoustic": _fields(AcousticParams), "burst": _fields(GilbertElliott)}  # fmt: skip
    for item in items:
        key, eq, text = str(item).partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key or not text:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE, e.g. scanner.sigma_range_m=0.2 or "
                             "acoustic.loss=0.1")  # fmt: skip
        if key in seen:
            raise ValueError(f"{flag}: {key} given twice")
        seen.add(key)
        path = key.split(".")
        section = path[0]
        if section not in SECTIONS or len(path) < 2 or len(path) > 3 or (len(path) == 3 and path[1] != "burst"):
            raise ValueError(f"{flag} {item!r}: KEY must be scanner.FIELD, acoustic.FIELD or acoustic.burst.FIELD, "
                             f"got {key!r}")  # fmt: skip
        if not _active(probe, section):
            raise ValueError(f"{flag} {item!r}: the {_WHAT[section]} is not used under --sensing {mode} "
                             f"(use --sensing {_MODES_WITH[section]})")  # fmt: skip
        field = path[-1]
        if key == "scanner.n_neighbours":
            raise ValueError(f"{flag} {item!r}: the neighbour count is the observation layout's: use --n-neighbours")
        names = allowed["burst"] if len(path) == 3 else allowed[section]
        if field not in names:
            raise ValueError(f"{flag} {item!r}: unknown {'.'.join(path[:-1])} field {field!r}; allowed: "
                             f"{', '.join(names)}")  # fmt: skip
        if key == "acoustic.burst":
            low = text.lower()
            if low not in ("true", "false", "1", "0"):
                raise ValueError(f"{flag} {item!r}: acoustic.burst must be true or false, got {text!r}")
            value = low in ("true", "1")
        else:
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{flag} {item!r}: VALUE must be a number, got {text!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"{flag} {item!r}: VALUE must be a finite number, got {text!r}")
        if len(path) == 3:
            burst = parts["acoustic"].setdefault("burst", {})
            if not isinstance(burst, dict):
                raise ValueError(f"{flag}: give acoustic.burst=true/false or acoustic.burst.FIELD values, not both")
            burst[field] = value
        else:
            if key == "acoustic.burst" and isinstance(parts["acoustic"].get("burst"), dict):
                raise ValueError(f"{flag}: give acoustic.burst=true/false or acoustic.burst.FIELD values, not both")
            parts[section][field] = value
    opts = {"mode": mode, **{k: v for k, v in parts.items() if v}}
    try:
        SensingSpec.from_options(opts)
    except (ValueError, TypeError) as exc:
        given = " ".join(f"{flag} {i}" for i in items)
        raise ValueError(f"{given}: {' '.join(str(exc).split())}") from None
    return opts


__all__ = ["describe", "from_json", "non_default", "options_text", "parse_options", "same", "spec_of", "to_json"]
