"""The package's shape: no function of ``MAX_FUNCTION_LINES`` lines or more in
``dran_lightning/`` (a function that long is several steps, each of which can have a name)."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: A function of this many lines (``def`` to its last line, docstring included) is too long.
MAX_FUNCTION_LINES = 60


def long_functions(source: str, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, int]]:
    """``(name, first line, lines)`` of every function or method in ``source`` (nested ones
    included) of ``limit`` lines or more."""
    return [
        (node.name, node.lineno, node.end_lineno - node.lineno + 1)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 >= limit
    ]


def test_long_functions_counts_from_def_to_the_last_line():
    body = "".join(f"    x{i} = {i}\n" for i in range(57))
    source = f'def short():\n    """Doc."""\n{body}\n\nclass A:\n    def long(self):\n'
    source += '        """Doc\n\n        over lines."""\n' + body.replace("    ", "        ")
    # short: def + docstring + 57 lines = 59; long: def + 3 docstring lines + 57 = 61
    assert long_functions(source) == [("long", 63, 61)]
    assert long_functions(source, limit=59) == [("short", 1, 59), ("long", 63, 61)]


def test_no_function_of_60_lines_or_more():
    offenders = [
        f"{path.relative_to(ROOT)}:{line} {name} ({lines} lines)"
        for path in sorted((ROOT / "dran_lightning").rglob("*.py"))
        for name, line, lines in long_functions(path.read_text(encoding="utf-8"))
    ]
    assert not offenders, f"functions of {MAX_FUNCTION_LINES} lines or more: {offenders}"


def layout_entries(markdown: str) -> tuple[list[str], list[str]]:
    """The entries of the code block under "## Layout and import direction": those indented
    under ``dran_lightning/`` and those at the top of the repository (``name/`` or
    ``name.py``, the first word of a line; continuation lines are skipped)."""
    section = markdown.split("## Layout and import direction", 1)[1]
    block = section.split("```", 2)[1]
    inner, top = [], []
    for line in block.splitlines()[1:]:
        word = line.split(maxsplit=1)[0] if line.strip() else ""
        if not (word.endswith("/") or word.endswith(".py")):
            continue
        indent = len(line) - len(line.lstrip())
        if indent == 2:
            inner.append(word)
        elif indent == 0 and word != "dran_lightning/":
            top.append(word)
    return inner, top


def test_layout_entries_reads_the_two_levels():
    text = (
        "## Layout and import direction\n\n```\ndran_lightning/\n  geometry/   Pose (imports: "
        "torch)\n                (imports: io.py)\n  cli.py      entry\ntests/      mirrors\n```\n"
    )
    assert layout_entries(text) == (["geometry/", "cli.py"], ["tests/"])


def test_the_architecture_layout_lists_the_modules_that_exist():
    inner, top = layout_entries((ROOT / "docs" / "architecture.md").read_text(encoding="utf-8"))
    package = ROOT / "dran_lightning"
    missing = [f"dran_lightning/{e}" for e in inner if not (package / e).exists()]
    missing += [e for e in top if not (ROOT / e).exists()]
    assert not missing, f"docs/architecture.md's layout lists what does not exist: {missing}"
    modules = {
        f"{p.name}/" if p.is_dir() else p.name
        for p in package.iterdir()
        if (p.is_dir() and p.name != "__pycache__") or (p.suffix == ".py" and p.stem != "__init__")
    }
    unlisted = [f"dran_lightning/{m}" for m in sorted(modules - set(inner))]
    assert not unlisted, f"docs/architecture.md's layout leaves out {unlisted}"


#: A signature in the document: a name (``f``, ``Class.f``, ``module.f``, or ``.f`` / ``f`` of
#: the class above it) followed directly by its argument list.
_SIGNATURE = re.compile(r"(?<![\w.@])(\.?[A-Za-z_][\w.]*)\(")


def _balanced(text: str, start: int) -> int:
    """The index just past the bracket that closes the one at ``text[start]``."""
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, "[": 1, "{": 1, ")": -1, "]": -1, "}": -1}.get(text[i], 0)
        if depth == 0:
            return i + 1
    raise ValueError(f"unbalanced brackets in {text[start:]!r}")


def _split_top(text: str, sep: str) -> list[str]:
    """``text`` split at the ``sep`` characters outside brackets and double quotes."""
    parts, depth, quote, current = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch == '"':  # the document's strings; an apostrophe is prose (T_init's)
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == sep and depth == 0:
            parts.append(current)
            current = ""
            continue
        current += ch
    return [*parts, current]


def shown_parameters(arguments: str) -> list[tuple[str, str | None]]:
    """``(name, default text or None)`` of each argument of a shown argument list: the name is
    the first word (``*args`` and ``**kwargs`` keep their stars), whatever follows it is its type,
    shape or meaning, and the text after a top-level ``=`` is its default (``""`` for
    ``device=``: a default that is not shown)."""
    out = []
    for argument in _split_top(arguments, ","):
        if not argument.strip():
            continue
        name = re.match(r"\s*(\*{0,2}[A-Za-z_]\w*)", argument)
        assert name, f"no parameter name in {argument!r}"
        pieces = _split_top(re.sub(r"[<>=!]=", "~~", argument), "=")  # not H >= 16
        default = pieces[-1].strip() if len(pieces) > 1 else None
        out.append((name.group(1), default))
    return out


def shown_signatures(markdown: str) -> list[tuple[str, str, str, str]]:
    """``(package, class or "", name, arguments)`` of every signature the document shows: in its
    python blocks (comments and ``class`` lines left out; an indented ``.f(...)`` or
    ``__init__(...)`` belongs to the class above it) and in its inline code spans
    (``f(...)``, ``Class.f(...)``, ``module.f(...)``). ``package`` is the one the section's
    heading names (``## io (`dran_lightning.io`)``), else ``dran_lightning``. Argument lists of
    ``...`` only (``.to(...)``) say nothing and are left out."""
    found = []
    for section in re.split(r"\n(?=## )", markdown):
        heading = re.match(r"## .*\(`(dran_lightning[\w.]*)`\)", section)
        package = heading.group(1) if heading else "dran_lightning"
        python = re.findall(r"```python\n(.*?)```", section, re.S)
        prose = re.sub(r"```.*?```", "", section, flags=re.S)
        for block in python:
            owner = ""
            text = "\n".join(line.split("#", 1)[0] for line in block.splitlines())
            for line in re.split(r"\n(?=\S)", text):  # one statement and its indented lines
                declared = re.match(r"(?:@dataclass\(frozen=True\) )?class (\w+)", line)
                if declared:
                    owner = declared.group(1)
                    line = line.split("\n", 1)[1] if "\n" in line else ""
                elif not line.startswith(" "):
                    owner = ""
                found += [(package, owner, *s) for s in _signatures_in(line)]
        for span in re.findall(r"`([^`]+)`", prose):
            found += [(package, "", *s) for s in _signatures_in(span)]
    return [s for s in found if s[3].strip() != "..."]


def _signatures_in(text: str) -> list[tuple[str, str]]:
    out, at = [], 0
    while match := _SIGNATURE.search(text, at):
        end = _balanced(text, match.end() - 1)
        out.append((match.group(1), text[match.end() : end - 1]))
        at = end
    return out


def _resolve(package: str, owner: str, name: str):
    """The objects of the package a shown signature can name (one, when it is right; the class
    for ``__init__``)."""
    import importlib
    import pkgutil

    if name.startswith(".") or (owner and "." not in name and name != owner):
        parts = [owner, *name.lstrip(".").split(".")]
    else:
        parts = name.split(".")
    if parts[-1] == "__init__":
        parts = parts[:-1]
    top = importlib.import_module(package)
    modules = (
        [top]
        + [
            importlib.import_module(m.name)
            for m in pkgutil.walk_packages(top.__path__, f"{package}.")
            if not m.name.rsplit(".", 1)[-1].startswith("_")
        ]
        if hasattr(top, "__path__")
        else [top]
    )
    candidates = {}
    for module in modules:
        if module.__name__.rsplit(".", 1)[-1] == parts[0] and len(parts) > 1:
            target, rest = module, parts[1:]
        elif hasattr(module, parts[0]):
            target, rest = getattr(module, parts[0]), parts[1:]
        else:
            continue
        for part in rest:
            target = getattr(target, part, None)
        if target is not None:  # a classmethod is bound anew at each lookup: its function
            candidates[id(getattr(target, "__func__", target))] = target
    return list(candidates.values())


def _default_matches(shown: str, default) -> bool:
    if shown == "":
        return True
    try:
        return ast.literal_eval(shown) == default
    except (ValueError, SyntaxError):  # a name: a function, a dtype
        return shown in (getattr(default, "__name__", None), repr(default), str(default))


def signature_problems(package: str, owner: str, name: str, arguments: str) -> list[str]:
    """What is wrong with a shown signature, against ``inspect.signature`` of the code."""
    where = name if not owner or name.startswith(owner) else f"{owner}.{name.lstrip('.')}"
    targets = _resolve(package, owner, name)
    if len(targets) != 1:
        return [f"{where} names {len(targets)} objects of {package}"]
    code = [
        p
        for p in inspect.signature(targets[0]).parameters.values()
        if p.name not in ("self", "cls")
    ]
    stars = {inspect.Parameter.VAR_POSITIONAL: "*", inspect.Parameter.VAR_KEYWORD: "**"}
    code_names = [stars.get(p.kind, "") + p.name for p in code]
    shown = shown_parameters(arguments)
    if [n for n, _ in shown] != code_names:
        return [
            f"{where}({', '.join(n for n, _ in shown)}): the code has ({', '.join(code_names)})"
        ]
    return [
        f"{where}: {n} = {d}, the code's default is {p.default!r}"
        for (n, d), p in zip(shown, code)
        if d is not None
        and (p.default is inspect.Parameter.empty or not _default_matches(d, p.default))
    ]


def test_shown_signatures_reads_blocks_and_spans():
    text = (
        "## geometry (`dran_lightning.geometry`)\n\n```python\nclass Pose:   # a (B, 3)\n"
        "    Pose(R, t)   # f(x)\n    .retract(delta (..., 6)) -> Pose; .to(...)\n"
        "interpolate(fmap (B, C, H, W), p2d, pad: int = 1,\n    return_gradients=False)\n```\n"
        "Then `lists.read(path, size=(1, 2))` and `Camera.from_colmap`.\n"
    )
    assert shown_signatures(text) == [
        ("dran_lightning.geometry", "Pose", "Pose", "R, t"),
        ("dran_lightning.geometry", "Pose", ".retract", "delta (..., 6)"),
        (
            "dran_lightning.geometry",
            "",
            "interpolate",
            "fmap (B, C, H, W), p2d, pad: int = 1,\n    return_gradients=False",
        ),
        ("dran_lightning.geometry", "", "lists.read", "path, size=(1, 2)"),
    ]
    assert shown_parameters("p3d (B,N,3) H >= 16, mask (B,N) bool | None = None, *s, device=") == [
        ("p3d", None),
        ("mask", "None"),
        ("*s", None),
        ("device", ""),
    ]


def test_signature_problems_names_a_wrong_signature():
    geometry = "dran_lightning.geometry"
    assert (
        signature_problems(geometry, "", "interpolate", "fmap, p2d, pad=1, return_gradients=False")
        == []
    )
    assert signature_problems(
        geometry, "", "interpolate", "fmap, p2d, pad=2, return_gradients=False"
    ) == ["interpolate: pad = 2, the code's default is 1"]
    assert signature_problems(geometry, "Camera", ".crop", "left_top, H, W") == [
        "Camera.crop(left_top, H, W): the code has (left_top, size)"
    ]


def test_the_architecture_signatures_are_the_code_signatures():
    shown = shown_signatures((ROOT / "docs" / "architecture.md").read_text(encoding="utf-8"))
    assert len(shown) >= 30, f"only {len(shown)} signatures found: the parser lost track"
    problems = [problem for signature in shown for problem in signature_problems(*signature)]
    assert not problems, "docs/architecture.md shows signatures the code does not have:\n" + (
        "\n".join(problems)
    )
