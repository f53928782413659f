"""The configuration reference, generated from the configuration dataclasses.

    python -m sim.config_reference > docs/configuration.md

Every key of the vehicle, controller and NMPC-solver files (:mod:`companion.config`) and of the
scenario files (:mod:`sim.scenario`), with its type, unit, default, the packaged value, the allowed
range and a description. Everything is read from the code: the fields and their comments from the
dataclasses' source, the allowed ranges from the error messages of their ``_check`` methods (the
same text a user sees for a bad value), the descriptions that the dataclasses lack from the
comments of the packaged YAML files. It lives in ``sim`` because the scenario keys do (``sim``
may import ``companion``, never the reverse). ``tests/test_docs.py`` fails when the committed page
differs from what this prints.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import sys
import textwrap
import types
import typing
from pathlib import Path

from companion import config

from . import scenario as scenario_module

__all__ = ["render", "main"]

UNIT_SUFFIXES = (
    ("_kgm2", "kg m²"), ("_kg", "kg"), ("_mps2", "m/s²"), ("_mps", "m/s"), ("_radps", "rad/s"),
    ("_rad", "rad"), ("_hz", "Hz"), ("_nms", "N m s"), ("_ns2pm2", "N s²/m²"), ("_ns2pm", "N s²/m"),
    ("_nms2pm", "N m s²/m"), ("_n", "N"), ("_m", "m"), ("_s", "s"), ("_per_s", "1/s"),
    ("_s_per_rad", "s/rad"), ("_radps_per_rthz", "rad/s/√Hz"), ("_mps2_per_rthz", "m/s²/√Hz"),
)


def _unit(name: str) -> str:
    best = ""
    unit = ""
    for suffix, u in UNIT_SUFFIXES:
        if name.endswith(suffix) and len(suffix) > len(best):
            best, unit = suffix, u
    return unit


# --------------------------------------------------------------------------- reading the source

_FIELD = re.compile(r"^    (\w+)\s*:\s*[^#]*?(?:#\s*(.*))?$")


def _field_comments(cls) -> dict[str, str]:
    """Field name -> its trailing comment, or the comment lines just above it, in the class source."""
    comments: dict[str, str] = {}
    pending: list[str] = []
    for line in inspect.getsource(cls).splitlines()[1:]:
        stripped = line.strip()
        if line.startswith("    def ") or line.startswith("    @"):
            break
        if stripped.startswith("#"):
            pending.append(stripped.lstrip("#").strip())
            continue
        match = _FIELD.match(line)
        if match and not stripped.startswith(('"', "'")):
            text = match.group(2) or ""
            if pending:
                text = " ".join(pending) + (f"; {text}" if text else "")
            comments[match.group(1)] = text.strip()
        pending = []
    return comments


def _source_text(node: ast.AST, namespace: dict) -> str:
    """An f-string or a string constant as the text a user reads: a placeholder that names only module
    constants is evaluated, any other is shown as ``{expression}``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        parts = []
        for value in node.values:
            if isinstance(value, ast.Constant):
                parts.append(str(value.value))
                continue
            expr = ast.unparse(value.value)
            names = {n.id for n in ast.walk(value.value) if isinstance(n, ast.Name)}
            if names and names <= set(namespace) and "self" not in names:
                try:
                    parts.append(str(eval(compile(ast.Expression(value.value), "<check>", "eval"), dict(namespace))))  # noqa: S307
                    continue
                except Exception:  # noqa: BLE001 (shown as the expression instead)
                    pass
            parts.append("{" + expr.replace("self.", "") + "}")
        return "".join(parts)
    return ast.unparse(node)


def _loop_keys(name: str, loops: list[ast.For]) -> list[str] | None:
    for loop in reversed(loops):
        target = loop.target
        names = [target.id] if isinstance(target, ast.Name) else [
            t.id for t in getattr(target, "elts", []) if isinstance(t, ast.Name)]
        if name not in names:
            continue
        if isinstance(loop.iter, ast.Tuple) and all(isinstance(e, ast.Constant) for e in loop.iter.elts):
            return [e.value for e in loop.iter.elts]
        # for i, v in enumerate(self.key) / enumerate(getattr(self, key))
        call = loop.iter
        if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "enumerate" and call.args:
            inner = call.args[0]
            if isinstance(inner, ast.Attribute) and isinstance(inner.value, ast.Name) and inner.value.id == "self":
                return [inner.attr]
            if isinstance(inner, ast.Call) and getattr(inner.func, "id", "") == "getattr" and len(inner.args) == 2:
                key = inner.args[1]
                if isinstance(key, ast.Name):
                    return _loop_keys(key.id, loops[:loops.index(loop)])
                if isinstance(key, ast.Constant):
                    return [key.value]
    return None


def _key_names(node: ast.AST, loops: list[ast.For]) -> list[str]:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value.split("[")[0]]
    if isinstance(node, ast.Name):
        return _loop_keys(node.id, loops) or []
    if isinstance(node, ast.JoinedStr) and node.values:
        first = node.values[0]
        if isinstance(first, ast.Constant):
            return [str(first.value).split("[")[0]]
        if isinstance(first, ast.FormattedValue) and isinstance(first.value, ast.Name):
            return _loop_keys(first.value.id, loops) or []
    return []


def _constraints(cls) -> dict[str, list[str]]:
    """Field name -> the conditions its ``_check`` states, in the words of its error messages."""
    check = getattr(cls, "_check", None)
    if check is None:
        return {}
    tree = ast.parse(textwrap.dedent(inspect.getsource(check)))
    namespace = vars(sys.modules[cls.__module__])
    found: dict[str, list[str]] = {}

    def add(keys, text):
        for key in keys:
            if text not in found.setdefault(key, []):
                found[key].append(text)

    def visit(node, loops):
        if isinstance(node, ast.For):
            loops = [*loops, node]
        if isinstance(node, ast.Call):
            name = getattr(node.func, "id", "")
            if name == "_positive" and len(node.args) >= 2:
                add(_key_names(node.args[1], loops), "> 0")
            elif name == "err" and len(node.args) >= 2:
                message = _source_text(node.args[1], namespace).split(", got")[0].strip()
                if not message.startswith("must"):
                    message = f"refused: {message}"
                add(_key_names(node.args[0], loops), message)
        for child in ast.iter_child_nodes(node):
            visit(child, loops)

    visit(tree, [])
    return found


# --------------------------------------------------------------------------- the packaged YAML files

def _yaml_comments(path: Path) -> dict[str, str]:
    """Dotted key -> the comment on its line (and on comment-only lines continuing it) in a YAML file."""
    comments: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    last = None
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        if line.lstrip().startswith("#"):
            if last is not None and len(line) - len(line.lstrip()) > 8:  # a continued trailing comment
                comments[last] = (comments.get(last, "") + " " + line.strip().lstrip("#").strip()).strip()
            continue
        match = re.match(r"^(\s*)(?:- )?(\w+):(.*)$", line)
        if not match:
            continue
        indent = len(match.group(1))
        while stack and stack[-1][0] >= indent:
            stack.pop()
        key = ".".join([k for _, k in stack] + [match.group(2)])
        rest = match.group(3)
        if "#" in rest:
            comments[key] = rest.split("#", 1)[1].strip()
        last = key
        stack.append((indent, match.group(2)))
    return comments


# --------------------------------------------------------------------------- rendering

def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if getattr(tp, "_from_config", None) is not None:
        return "see below"
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return f"{_type_name(inner[0])} or null"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        names = {_type_name(a) for a in args}
        return f"list of {len(args)} {names.pop()}s" if len(names) == 1 else "list"
    if dataclasses.is_dataclass(tp):
        return "mapping"
    return {float: "number", int: "integer", bool: "true/false", str: "string", dict: "mapping"}.get(tp, str(tp))


def _value(value) -> str:
    if dataclasses.is_dataclass(value):
        return "(mapping)"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (tuple, list)):
        if value and all(dataclasses.is_dataclass(v) for v in value):
            return f"({len(value)} entries)"
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else "{" + ", ".join(f"{k}: {_value(v)}" for k, v in value.items()) + "}"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _doc(cls, whole: bool = False) -> str:
    doc = cls.__doc__ or ""
    if doc.startswith(cls.__name__ + "("):  # the signature dataclasses write for a class without a docstring
        return ""
    doc = inspect.cleandoc(doc)
    if whole:
        return doc
    return " ".join(doc.split("\n\n")[0].split())


_DOC_KEY = re.compile(r"``(\w+)``(?: \([^)]*\))?: (.+?)(?:\.(?=\s|$)|;|$)", re.S)


def _docstring_keys(cls) -> dict[str, str]:
    """Key -> the sentence a class docstring gives it (``key``: text.)."""
    found = {}
    for match in _DOC_KEY.finditer(_doc(cls, whole=True)):
        found.setdefault(match.group(1), " ".join(match.group(2).split()))
    return found


def _sections(cls, prefix: str, packaged, yaml_comments: dict[str, str], parent_unit: str = ""):
    """(prefix, class, rows) for ``cls`` and, depth first, each nested dataclass."""
    hints = typing.get_type_hints(cls)
    comments = _field_comments(cls)
    from_docstring = _docstring_keys(cls)
    limits = _constraints(cls)
    rows, nested = [], []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if f.default is not dataclasses.MISSING:
            default = _value(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = _value(f.default_factory())
        else:
            default = "required"
        value = getattr(packaged, f.name) if packaged is not None else None
        shown = _value(value) if packaged is not None else ""
        description = comments.get(f.name) or yaml_comments.get(key, "") or from_docstring.get(f.name, "")
        unit = _unit(f.name) or parent_unit
        rows.append((key, _type_name(tp), unit, default, shown, "; ".join(limits.get(f.name, [])), description))
        inner = tp
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            inner = [a for a in typing.get_args(tp) if a is not type(None)][0]
        if dataclasses.is_dataclass(inner) and getattr(inner, "_from_config", None) is None:
            nested.append((f"{key}.", inner, value if dataclasses.is_dataclass(value) else None, _unit(f.name)))
        elif typing.get_origin(inner) is tuple:
            args = typing.get_args(inner)
            if len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
                first = value[0] if value else None
                nested.append((f"{key}[].", args[0], first, ""))
        elif getattr(inner, "_from_config", None) is not None:
            nested.append((f"{key}", inner, None, ""))
    yield prefix, cls, rows
    for p, c, v, u in nested:
        if getattr(c, "_from_config", None) is not None:
            yield p, c, None
        else:
            yield from _sections(c, p, v, yaml_comments, u)


def _render_file(title: str, intro: str, cls, packaged, yaml_path: Path | None, packaged_label: str) -> list[str]:
    out = [f"## {title}", "", intro, ""]
    comments = _yaml_comments(yaml_path) if yaml_path is not None else {}
    for prefix, c, rows in _sections(cls, "", packaged, comments):
        heading = (f"`{prefix}`" if rows is None else f"`{prefix}*`") if prefix else "top level"
        out += [f"### {heading} ({c.__name__})", ""]
        if rows is None:  # a key with a form of its own (a word or a mapping): its whole docstring
            out += [_doc(c, whole=True), ""]
            continue
        doc = _doc(c)
        if doc:
            out += [doc, ""]
        column = f" {packaged_label} |" if packaged is not None else ""
        out.append("| key | type | unit | default |" + column + " allowed | description |")
        out.append("|---|---|---|---|" + ("---|" if packaged is not None else "") + "---|---|")
        for key, tp, unit, default, shown, allowed, description in rows:
            cells = [f"`{key}`", tp, unit, default] + ([shown] if packaged is not None else []) + [allowed, description]
            out.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        out.append("")
    return out


def render() -> str:
    """The whole page, Markdown."""
    vehicle_path = config.default_path("vehicle")
    controller_path = config.default_path("controller")
    solver_path = config.default_path("nmpc_solver")
    out = [
        "# Configuration reference",
        "",
        "Generated by `python -m sim.config_reference > docs/configuration.md` from the configuration",
        "dataclasses (`companion/config.py`, `sim/scenario.py` and the types they use); do not edit by hand.",
        "",
        "Every file is YAML with a `schema` and `version` header; unknown keys are refused, and every",
        "error names the file and the dotted key, e.g. `my_quad.yaml: key 'inertia_kgm2.zz': must be > 0,",
        "got 0.0`. *default* is the value a key takes when the file leaves it out (*required*: it must be",
        "given); *packaged* is the value in the file shipped with the package; *allowed* is what the",
        "loader checks, in the words of its error message. Frames: body x forward, y left, z up; inertial",
        "x north, y west, z up. Rotors are PX4 quad-X motors 1–4 (1 front-right, 2 rear-left, 3 front-left,",
        "4 rear-right).",
        "",
        "| file | schema | passed as | packaged |",
        "|---|---|---|---|",
        "| vehicle | `schema: vehicle`, `version: 1` | `--vehicle FILE` (companion commands), `vehicle:` in a scenario | `companion/defaults/clover42.yaml` (Coex Clover 4.2, Table I); also `clover42_2000dps.yaml`, `iris_sitl.yaml` |",
        "| controller | `schema: controller`, `version: 1` | `--controller-config FILE` of `python -m companion run`; packaged otherwise | `companion/defaults/controller.yaml` (Table II, Sec. IV-B) |",
        "| NMPC solver | `schema: nmpc_solver`, `version: 1` | `--solver-config FILE` of `python -m companion run`, `--solver FILE` of `benchmarks/nmpc.py`; packaged otherwise | `companion/defaults/solver.yaml` (Table III) |",
        "| scenario | `schema: scenario`, `version: 1` | `python -m sim scenario FILE`, `sim sitl FILE`, `sim run --scenario FILE` (or a packaged name) | `sim/scenarios/*.yaml` |",
        "",
    ]
    out += _render_file("Vehicle", "The physical vehicle (SI units). Measure every value for your own vehicle; see "
                        "[px4-setup.md](px4-setup.md).", config.Vehicle, config.load_vehicle(), vehicle_path, "packaged (Clover 4.2)")
    out += _render_file("Controller", "The fault-tolerant controller: sampling period, the NMPC cost weights (Table II), "
                        "the rate penalty (eq. 11), the diagnosis and the disturbance observer.",
                        config.ControllerSettings, config.load_controller(), controller_path, "packaged")
    out += _render_file("NMPC solver", "C/GMRES settings (Table III) and the numerical safeguards of this implementation.",
                        config.SolverSettings, config.load_solver(), solver_path, "packaged")
    out += _render_file("Scenario", "A simulated flight: duration, vehicle, initial state, fault schedule, sensors, "
                        "telemetry rates, plant mismatch, ground and wind. Keys of the vehicle given in "
                        "`vehicle_overrides` are the vehicle keys above.",
                        scenario_module._ScenarioFile, None, None, "")
    return "\n".join(out).rstrip() + "\n"


def main(argv=None) -> int:
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    sys.exit(main())
