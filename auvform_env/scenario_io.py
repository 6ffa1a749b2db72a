"""Scenario files: a :class:`~auvform_env.scenarios.Scenario` as TOML, and back.

``to_toml`` writes every field (floats as ``repr``, so ``from_toml(to_toml(s)) == s``);
``from_toml`` / ``load_scenario`` read with the standard library's ``tomllib`` and check
every key. Any problem is one ``ValueError`` of the form ``"{source}:{line}: {key}: {what}"``,
e.g. ``my.toml:12: slots[1].rho_d: must be > 0 (m), got -1.0`` (array-of-table indices count
from 0). :func:`resolve_scenario` turns a name, a ``.toml`` path or a Scenario into a Scenario.

The file layout (``auvform scenarios --export F4`` prints a complete one)::

    name = "F4"                 # top-level keys: name, description, figure, duration, limits,
    leader0 = [x, y, phi, u, v, r]                      # current, leader0, followers0
    followers0 = [[x, y, phi, u, v, r], ...]            # one per slot
    [path]                      # type = "radial" | "line" | "lissajous" | "waypoint", then its fields;
                                # or type = "python", class = "module:Class" (a user Path subclass)
    [[slots]]                   # rho_d, phibar, kappa, omega_s; one table per follower
    [[disturbances]]            # t0, t1, force = [F_u, F_v, tau_r]   (optional)
    [[param_changes]]           # t0, t1, factors = { m11 = 16.0, ... } (optional)
    [vehicle]                   # VehicleParams fields (optional, Table I defaults)
    [gains]                     # Gains fields (optional, Table II defaults)
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib

from . import references
from .params import Gains, VehicleParams
from .references import LinePath, RadialPath
from .scenarios import COEFF_NAMES, SCENARIOS, Disturbance, ParamChange, Scenario, Slot, get_scenario

# Path classes a file can name, by ``[path] type``. references.PATH_TYPES is the registry once it
# exists there (radial, line, lissajous, waypoint); until then, the two classes defined here.
PATH_TYPES = getattr(references, "PATH_TYPES", None) or {"radial": RadialPath, "line": LinePath}

# Arrays of a fixed length, and what their entries mean (for the error messages).
_VECTORS = {
    "leader0": (6, "x, y, phi, u, v, r"),
    "followers0": (6, "x, y, phi, u, v, r"),
    "current": (2, "earth-frame water velocity x, y (m/s)"),
    "force": (3, "F_u, F_v, tau_r (N, N, N m)"),
    "k": (3, "k1, k2, k3"),
    "K": (3, "K1, K2, K3"),
    "gamma": (3, "gamma1, gamma2, gamma3"),
}
_SCENARIO_SCALARS = ("name", "description", "figure", "duration", "limits", "current", "leader0", "followers0")
_SCENARIO_TABLES = ("path", "slots", "disturbances", "param_changes", "vehicle", "gains")
_AOT = {"slots": Slot, "disturbances": Disturbance, "param_changes": ParamChange}


# ----------------------------------------------------------------------------- writing


def _str(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(v, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float) or (hasattr(v, "dtype") and getattr(v, "ndim", 1) == 0):
        v = float(v)
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return _str(v)
    if isinstance(v, (tuple, list)) or hasattr(v, "tolist"):
        items = v.tolist() if hasattr(v, "tolist") else v
        return "[" + ", ".join(_value(x, where) for x in items) + "]"
    raise ValueError(f"{where}: cannot write a {type(v).__name__} ({v!r}) to TOML")


def _float(v) -> str:
    return _value(float(v), "")


def _importable(cls) -> str | None:
    """``module:QualName`` of a class that a later process can import, else None."""
    mod, qual = getattr(cls, "__module__", ""), getattr(cls, "__qualname__", "")
    if not mod or mod == "__main__" or "<locals>" in qual:
        return None
    return f"{mod}:{qual}"


def _path_type(path) -> str:
    for name, cls in PATH_TYPES.items():
        if type(path) is cls:
            return name
    if _importable(type(path)) and (dataclasses.is_dataclass(path) or not _init_takes_arguments(type(path))):
        return "python"
    raise ValueError(
        f"cannot write a path of class {type(path).__name__} to a scenario file; "
        f"the path types that can be written are {', '.join(f'{n} ({c.__name__})' for n, c in PATH_TYPES.items())}, "
        "and 'python': a Path subclass importable from a module (not __main__, not defined inside a function) "
        "that is a dataclass or takes no constructor arguments"
    )


def _init_takes_arguments(cls) -> bool:
    import inspect

    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):
        return True
    return any(p.default is inspect.Parameter.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
               for p in sig.parameters.values())  # fmt: skip


def _path_lines(path) -> list:
    ptype = _path_type(path)
    lines = [f"type = {_str(ptype)}"]
    if ptype == "python":
        lines.append(f"class = {_str(_importable(type(path)))}  # imported when the file is loaded")
        return lines + (_fields_lines(path, "path") if dataclasses.is_dataclass(path) else [])
    return lines + _fields_lines(path, "path")


def _fields_lines(obj, where: str) -> list:
    return [
        f"{f.name} = {_value(getattr(obj, f.name), f'{where}.{f.name}')}" for f in dataclasses.fields(obj) if f.init
    ]


def to_toml(scenario: Scenario) -> str:
    """The scenario as a TOML document (every field; floats exact). See the module docstring."""
    s = scenario
    path_lines = _path_lines(s.path)
    lines = [
        "# auvform scenario file: auvform_env.scenario_io.load_scenario(PATH), auvform simulate --scenario-file PATH",
        f"name = {_str(s.name)}",
        f"description = {_str(s.description)}",
        f"figure = {_str(s.figure)}",
        f"duration = {_float(s.duration)}  # s",
        f'limits = {_str(s.limits)}  # "none" or "realistic"',
        f"current = [{', '.join(_float(c) for c in s.current)}]  # earth-frame water velocity (m/s)",
        "# initial states (x, y, phi, u, v, r) in m, m, rad, m/s, m/s, rad/s",
        f"leader0 = [{', '.join(_float(c) for c in s.leader0)}]",
        "followers0 = [",
        *(f"    [{', '.join(_float(c) for c in f)}]," for f in s.followers0),
        "]",
        "",
        "[path]",
        *path_lines,
    ]
    for i, sl in enumerate(s.slots):
        lines += [
            "",
            "[[slots]]" + ("  # rho_d (m), phi_d = phibar + omega_s t - kappa phi (rad, rad/s)" if i == 0 else ""),
        ]
        lines += [f"{k} = {_float(getattr(sl, k))}" for k in ("rho_d", "phibar", "kappa", "omega_s")]
    for d in s.disturbances:
        lines += ["", "[[disturbances]]  # force on every vehicle for t0 <= t < t1 (s)"]
        lines += [f"t0 = {_float(d.t0)}", f"t1 = {_float(d.t1)}", f"force = [{', '.join(_float(x) for x in d.force)}]"]
    for p in s.param_changes:
        lines += ["", "[[param_changes]]  # plant-only coefficient factors for t0 <= t < t1 (s)"]
        facs = ", ".join(f"{n} = {_float(f)}" for n, f in p.factors)
        lines += [f"t0 = {_float(p.t0)}", f"t1 = {_float(p.t1)}", f"factors = {{ {facs} }}" if facs else "factors = {}"]
    lines += ["", "[vehicle]  # Table I", *_fields_lines(s.vehicle, "vehicle")]
    lines += ["", "[gains]  # Table II", *_fields_lines(s.gains, "gains")]
    return "\n".join(lines) + "\n"


def save_scenario(scenario: Scenario, path) -> None:
    """Write :func:`to_toml` of ``scenario`` to ``path`` (UTF-8)."""
    text = to_toml(scenario)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


# ----------------------------------------------------------------------------- locating keys in the text

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?")
_KEY = re.compile(r"""^\s*((?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')(?:\s*\.\s*(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*'))*)\s*=""")


def _split_key(key: str) -> list:
    return [p.strip().strip("\"'") for p in re.findall(r"""[A-Za-z0-9_-]+|"[^"]*"|'[^']*'""", key)]


def _depth_change(text: str) -> int:
    """Net [ / { nesting of a line's value, ignoring strings and comments."""
    depth, quote, i = 0, None, 0
    while i < len(text):
        ch = text[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1
            elif ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        i += 1
    return depth


def _key_lines(text: str) -> dict:
    """Map key paths (tuples of names and array-of-table indices) to 1-based line numbers."""
    found, counts, table, depth = {(): 1}, {}, (), 0
    array_key, elem = (), 0  # the open multi-line array and its next element's index
    ml = None  # the delimiter of an open multi-line string
    for n, line in enumerate(text.splitlines(), 1):
        if ml:
            if line.count(ml) % 2:
                ml = None
            continue
        if depth > 0:
            if depth == 1 and line.lstrip()[:1] in ("[", "{"):
                found.setdefault(array_key + (elem,), n)
                elem += 1
            depth = max(0, depth + _depth_change(line))
            continue
        m = _HEADER.match(line)
        if m and not _KEY.match(line):
            parts, resolved = _split_key(m.group(2)), []
            for p in parts[:-1]:
                resolved.append(p)
                if tuple(resolved) in counts:
                    resolved.append(counts[tuple(resolved)])
            resolved.append(parts[-1])
            if m.group(1) == "[[":
                idx = counts.get(tuple(resolved), -1) + 1
                counts[tuple(resolved)] = idx
                resolved.append(idx)
            table = tuple(resolved)
            found.setdefault(table, n)
            continue
        m = _KEY.match(line)
        if m:
            array_key, elem = table + tuple(_split_key(m.group(1))), 0
            found.setdefault(array_key, n)
            value = line[m.end() :]
            ml = next((q for q in ('"""', "'''") if value.count(q) % 2), None)
            depth = 0 if ml else max(0, _depth_change(value))
    return found


class _Reader:
    def __init__(self, text: str, source: str):
        self.text, self.source = text, source
        self._lines = None

    def line(self, key: tuple) -> int:
        if self._lines is None:
            self._lines = _key_lines(self.text)
        for k in range(len(key), -1, -1):
            if key[:k] in self._lines:
                return self._lines[key[:k]]
        return 1

    def fail(self, key: tuple, what: str):
        name = "".join(f"[{k}]" if isinstance(k, int) else (f".{k}" if i else k) for i, k in enumerate(key))
        raise ValueError(f"{self.source}:{self.line(key)}: {name or '<top level>'}: {what}")

    # --- values

    def table(self, value, key):
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {value!r}")
        return value

    def keys(self, table: dict, key: tuple, allowed, required=()):
        for k in table:
            if k not in allowed:
                self.fail(key + (k,), f"unknown key; allowed: {', '.join(allowed)}")
        for k in required:
            if k not in table:
                self.fail(key + (k,), f"missing key (required: {', '.join(required)})")

    def number(self, value, key):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"must be a number, got {_show(value)}")
        return float(value)

    def string(self, value, key):
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_show(value)}")
        return value

    def vector(self, value, key, n=None, meaning=""):
        if not isinstance(value, list):
            self.fail(key, f"must be an array of numbers, got {_show(value)}")
        if n is not None and len(value) != n:
            self.fail(key, f"must be {n} numbers ({meaning}), got {len(value)}: {_show(value)}")
        return tuple(self.number(v, key) for v in value)

    def nested(self, value, key):
        """A tuple field of unknown shape (user path parameters): arrays become tuples, numbers stay."""
        if isinstance(value, list):
            return tuple(self.nested(v, key) for v in value)
        if isinstance(value, (bool, int, float, str)):
            return value
        self.fail(key, f"must be numbers or arrays of numbers, got {_show(value)}")

    def by_annotation(self, value, key, annotation: str):
        ann = str(annotation).replace("typing.", "")
        if ann in ("float", "int | float", "float | int"):
            return self.number(value, key)
        if ann == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(key, f"must be an integer, got {_show(value)}")
            return value
        if ann == "str":
            return self.string(value, key)
        if ann == "bool":
            if not isinstance(value, bool):
                self.fail(key, f"must be true or false, got {_show(value)}")
            return value
        if key[-1] in _VECTORS:
            return self.vector(value, key, *_VECTORS[key[-1]])
        return self.nested(value, key)

    # --- dataclasses

    def build(self, cls, kwargs: dict, key: tuple):
        """``cls(**kwargs)``, with the class's own ValueError pinned to the key it names."""
        try:
            return cls(**kwargs)
        except (ValueError, TypeError) as exc:
            msg = str(exc)
            m = re.match(r"^([A-Za-z_]\w*)\.([A-Za-z_]\w*)\b", msg)
            if m and m.group(2) in kwargs:
                rest = msg[m.end() :].lstrip()
                self.fail(
                    key + (m.group(2),), rest if rest.startswith("must") else re.sub(rf"\b{m.group(1)}\.", "", msg)
                )
            m = re.search(r"factor for (\w+)", msg)
            if m and "factors" in kwargs:
                self.fail(key + ("factors", m.group(1)), msg[msg.index("must") :] if "must" in msg else msg)
            self.fail(key, re.sub(r"\b[A-Z]\w*\.(?=\w)", "", msg, count=1))

    def fields_of(self, cls, table: dict, key: tuple, skip=()):
        """A dataclass from a table of its init fields, each converted by its annotation."""
        fs = [f for f in dataclasses.fields(cls) if f.init and f.name not in skip]
        allowed = [f.name for f in fs]
        required = [f.name for f in fs if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        self.keys({k: v for k, v in table.items() if k not in skip}, key, allowed, required)
        kw = {f.name: self.by_annotation(table[f.name], key + (f.name,), f.type) for f in fs if f.name in table}
        return self.build(cls, kw, key)

    def path(self, table, key=("path",)):
        table = self.table(table, key)
        if "type" not in table:
            self.fail(key + ("type",), f"missing key; one of {', '.join(map(repr, PATH_TYPES))}")
        ptype = table["type"]
        if ptype == "python":
            return self.python_path(table, key)
        if not isinstance(ptype, str) or ptype not in PATH_TYPES:
            self.fail(key + ("type",), f"unknown path type {_show(ptype)}; allowed: {', '.join(PATH_TYPES)}, 'python'")
        return self.fields_of(PATH_TYPES[ptype], table, key, skip=("type",))

    def python_path(self, table, key):
        """``type = "python"``: ``class = "module:QualName"`` of a Path subclass, imported (this runs that
        module's code, as importing it in Python would), built from the table's other keys."""
        import importlib

        spec = table.get("class")
        if not isinstance(spec, str) or ":" not in spec:
            self.fail(key + ("class",), f"must be 'module:ClassName' of a Path subclass, got {_show(spec)}")
        mod, qual = spec.split(":", 1)
        try:
            obj = importlib.import_module(mod)
            for part in qual.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            self.fail(key + ("class",), f"cannot import {spec!r}: {exc}")
        if not (isinstance(obj, type) and issubclass(obj, references.Path)):
            self.fail(key + ("class",), f"{spec!r} is not a Path subclass")
        if dataclasses.is_dataclass(obj):
            return self.fields_of(obj, table, key, skip=("type", "class"))
        self.keys({k: v for k, v in table.items() if k not in ("type", "class")}, key, [])
        return obj()

    def param_change(self, table, key):
        table = self.table(table, key)
        self.keys(table, key, ("t0", "t1", "factors"), ("t0", "t1"))
        facs = self.table(table.get("factors", {}), key + ("factors",))
        self.keys(facs, key + ("factors",), COEFF_NAMES)
        factors = tuple((n, self.number(v, key + ("factors", n))) for n, v in facs.items())
        t0, t1 = (self.number(table[k], key + (k,)) for k in ("t0", "t1"))
        return self.build(ParamChange, {"t0": t0, "t1": t1, "factors": factors}, key)

    def scenario(self, doc: dict) -> Scenario:
        allowed = _SCENARIO_SCALARS + _SCENARIO_TABLES
        required = ("name", "path", "slots", "leader0", "followers0")
        self.keys(doc, (), allowed, required)
        kw = {}
        for k in ("name", "description", "figure", "limits"):
            if k in doc:
                kw[k] = self.string(doc[k], (k,))
        kw.setdefault("description", "")
        if "duration" in doc:
            kw["duration"] = self.number(doc["duration"], ("duration",))
        for k in ("current", "leader0"):
            if k in doc:
                kw[k] = self.vector(doc[k], (k,), *_VECTORS[k])
        if not isinstance(doc["followers0"], list):
            self.fail(("followers0",), f"must be an array of states, got {_show(doc['followers0'])}")
        kw["followers0"] = tuple(
            self.vector(f, ("followers0", i), *_VECTORS["followers0"]) for i, f in enumerate(doc["followers0"])
        )
        kw["path"] = self.path(doc["path"])
        for k, cls in _AOT.items():
            if k not in doc:
                continue
            if not isinstance(doc[k], list):
                self.fail((k,), f"must be an array of tables ([[{k}]]), got {_show(doc[k])}")
            items = []
            for i, t in enumerate(doc[k]):
                if cls is ParamChange:
                    items.append(self.param_change(t, (k, i)))
                else:
                    items.append(self.fields_of(cls, self.table(t, (k, i)), (k, i)))
            kw[k] = tuple(items)
        for k, cls in (("vehicle", VehicleParams), ("gains", Gains)):
            if k in doc:
                kw[k] = self.fields_of(cls, self.table(doc[k], (k,)), (k,))
        return self.build(Scenario, kw, ())


def _show(value) -> str:
    kind = {bool: "a boolean", str: "a string", dict: "a table", list: "an array"}.get(type(value))
    return f"{value!r} ({kind})" if kind else repr(value)


# ----------------------------------------------------------------------------- reading


def from_toml(text: str, source: str = "<string>") -> Scenario:
    """Parse a scenario file's text; any problem is one ValueError ``"{source}:{line}: {key}: {what}"``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\s*\(at line (\d+), column (\d+)\)", msg)
        if m:
            line, what = int(m.group(1)), f"{msg[: m.start()]} (column {m.group(2)})"
        else:
            line, what = max(1, len(text.splitlines())), re.sub(r"\s*\(at end of document\)", "", msg) + " (at the end)"
        raise ValueError(f"{source}:{line}: TOML syntax error: {what}") from None
    return _Reader(text, source).scenario(doc)


def load_scenario(path) -> Scenario:
    """Read a scenario file (see :func:`from_toml`); an unreadable file is a ValueError naming it."""
    source = os.fspath(path)
    try:
        with open(source, "rb") as fh:
            text = fh.read().decode("utf-8")
    except FileNotFoundError:
        raise ValueError(f"{source}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{source}: cannot read the scenario file: {exc}") from None
    return from_toml(text, source)


def resolve_scenario(spec):
    """A Scenario from a Scenario (as is), a registered name, or a ``.toml`` path; ``"random"`` stays ``"random"``."""
    if isinstance(spec, Scenario):
        return spec
    if isinstance(spec, os.PathLike):
        return load_scenario(spec)
    if isinstance(spec, str):
        if spec == "random":
            return "random"
        if spec in SCENARIOS:
            return get_scenario(spec)
        if spec.endswith(".toml"):
            return load_scenario(spec)
    raise ValueError(
        f"scenario must be a registered name ({', '.join(SCENARIOS)}), 'random', a Scenario "
        f"or a path to a .toml scenario file, got {spec!r}"
    )


__all__ = [
    "PATH_TYPES",
    "to_toml",
    "from_toml",
    "load_scenario",
    "save_scenario",
    "resolve_scenario",
]
