"""The docs cannot fall behind the code: docs/ARCHITECTURE.md names exactly the modules that exist,
its import rules hold, and every citation of docs/REFERENCE.md names one of its sections."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "urbannav_jax"
ARCHITECTURE = REPO / "docs" / "ARCHITECTURE.md"
REFERENCE = REPO / "docs" / "REFERENCE.md"

# A backticked path whose first segment is one of these starts at the repository root; any other
# path is relative to urbannav_jax/ (docs/ARCHITECTURE.md, second paragraph).
ROOT_NAMES = {"urbannav_jax", "train.py", "configs", "benchmarks", "tests", "docs", "examples", "README.md",
              "pyproject.toml"}

# The section titles code cites as `docs/REFERENCE.md, "<Title>"`; renaming one breaks citations.
REFERENCE_TITLES = (
    "Task", "Dataset layout", "Sampler", "Architecture", "Losses", "Metrics", "Training recipe",
    "Published numbers", "Data construction", "Baselines", "Deployment",
)

_BACKTICKED_PATH = re.compile(r"`([A-Za-z0-9_.][A-Za-z0-9_./-]*?(?:\.py|/))`")


def _section(text: str, title: str) -> str:
    """The body of the level-2 section ``title`` (up to the next level-2 heading)."""
    match = re.search(rf"^## {re.escape(title)}\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"docs/ARCHITECTURE.md: no '## {title}' section"
    return match.group(1)


def _resolve(name: str) -> Path:
    first = name.split("/", 1)[0]
    return REPO / name if first in ROOT_NAMES else PACKAGE / name


def _named_paths() -> tuple[set[Path], set[Path]]:
    """(modules, directories) the doc names: every backticked ``*.py`` anywhere, and every
    backticked ``dir/`` in the module map (elsewhere ``checkpoints/`` and such are run outputs)."""
    text = ARCHITECTURE.read_text(encoding="utf-8")
    modules = {_resolve(m) for m in _BACKTICKED_PATH.findall(text) if m.endswith(".py")}
    dirs = {_resolve(d).resolve() for d in _BACKTICKED_PATH.findall(_section(text, "Module map")) if d.endswith("/")}
    return {m.resolve() for m in modules}, dirs


def _package_modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_the_doc_names_exists():
    modules, dirs = _named_paths()
    assert modules and dirs, "docs/ARCHITECTURE.md names no modules: has the backtick convention changed?"
    missing = sorted(str(p.relative_to(REPO)) for p in modules | dirs if not p.exists())
    assert not missing, f"docs/ARCHITECTURE.md names modules that do not exist: {missing}"


def test_every_module_is_named_in_the_doc():
    modules, dirs = _named_paths()
    unnamed = [p for p in _package_modules() if p.name != "__init__.py" and p.resolve() not in modules]
    unnamed_packages = [p.parent for p in _package_modules() if p.name == "__init__.py"
                        and p.parent.resolve() not in dirs]
    missing = sorted(str(p.relative_to(PACKAGE)) for p in unnamed) + sorted(
        str(p.relative_to(PACKAGE)) + "/" for p in unnamed_packages if p != PACKAGE)
    if PACKAGE in unnamed_packages:
        missing.append("urbannav_jax/")
    assert not missing, f"modules missing from docs/ARCHITECTURE.md (add a row each): {missing}"


# ----------------------------------------------------------------------------- import rules


def _imports(path: Path) -> set[str]:
    """Absolute module names imported anywhere in a file (function-level imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _third_party(names: set[str]) -> set[str]:
    tops = {n.split(".")[0] for n in names}
    return {t for t in tops if t not in sys.stdlib_module_names and t not in ("__future__", "urbannav_jax")}


@pytest.mark.parametrize("module, allowed", [
    *((f"config/{m}.py", {"yaml"}) for m in ("__init__", "fields", "data", "model", "training", "evaluation",
                                             "curate", "schema", "loading", "validation")),
    ("errors.py", set()),
    ("atomic.py", set()),
    ("__init__.py", set()),
    ("metrics.py", {"numpy"}),
    ("tables.py", set()),
    ("data/store.py", {"numpy"}),
    ("data/store_format.py", {"numpy"}),
    ("data/store_writer.py", {"numpy"}),
    ("data/geometry.py", {"numpy"}),
    ("data/sampling.py", {"numpy"}),
])
def test_light_modules_import_only_what_the_doc_allows(module, allowed):
    extra = _third_party(_imports(PACKAGE / module)) - allowed
    assert not extra, f"urbannav_jax/{module} imports {sorted(extra)} (docs/ARCHITECTURE.md, 'Import rules')"


@pytest.mark.parametrize("module", ["models/layers.py", "models/film_image.py", "models/policy.py"])
def test_model_modules_read_only_the_config(module):
    ours = {n for n in _imports(PACKAGE / module) if n.startswith("urbannav_jax.")}
    allowed = ("urbannav_jax.config", "urbannav_jax.errors", "urbannav_jax.models")
    extra = sorted(n for n in ours if not n.startswith(allowed))
    assert not extra, f"urbannav_jax/{module} imports {extra} (docs/ARCHITECTURE.md, 'Import rules')"


def test_nothing_imports_the_command_line_layer():
    """cli.py sits on top: it imports the package, the package never imports it (config_args.py
    is what sweep and benchmark share with it)."""
    importers = sorted(str(p.relative_to(PACKAGE)) for p in _package_modules()
                       if p.name != "cli.py" and {"urbannav_jax.cli"} & _imports(p))
    assert not importers, f"these import urbannav_jax.cli (docs/ARCHITECTURE.md, 'Import rules'): {importers}"


def test_torch_is_imported_only_by_the_checkpoint_importer():
    importers = sorted(str(p.relative_to(PACKAGE)) for p in _package_modules() if "torch" in _third_party(_imports(p)))
    assert importers in ([], ["interop/torch_import.py"]), f"torch imported by {importers}"


# ----------------------------------------------------------------------------- layers


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _project_imports(path: Path, modules: set[str]) -> set[str]:
    """The package's modules a file imports, anywhere in it (functions and ``TYPE_CHECKING`` too);
    ``from pkg import sub`` is an import of ``pkg.sub``, not of ``pkg/__init__.py``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            subs = {f"{base}.{a.name}" for a in node.names} & modules
            out |= subs if len(subs) == len(node.names) else subs | {base}
    return {m for m in out if m in modules and m != name}


def _import_graph() -> dict[str, set[str]]:
    paths = {_module_name(p): p for p in _package_modules()}
    return {m: _project_imports(p, set(paths)) for m, p in paths.items()}


def _room(module: str) -> str:
    """``urbannav_jax.data.store`` -> ``data/``; ``urbannav_jax.tables`` -> ``tables.py``."""
    parts = module.split(".")
    if len(parts) == 1:
        return "urbannav_jax/"
    return f"{parts[1]}/" if (PACKAGE / parts[1]).is_dir() else f"{parts[1]}.py"


def _layers() -> dict[str, int]:
    """{room: layer} from docs/ARCHITECTURE.md's 'Layers' table."""
    section = _section(ARCHITECTURE.read_text(encoding="utf-8"), "Layers")
    rows = re.findall(r"^\| (\d+) [^|]*\|([^|]*)\|\s*$", section, re.M)
    assert rows, "docs/ARCHITECTURE.md: the 'Layers' section has no table rows"
    return {room: int(n) for n, cells in rows for room in re.findall(r"`([^`]+)`", cells)}


def test_every_room_has_one_layer():
    layers = _layers()
    rooms = {_room(m) for m in _import_graph()}
    assert rooms == set(layers), (f"docs/ARCHITECTURE.md 'Layers': rooms without a layer "
                                  f"{sorted(rooms - set(layers))}, named but absent {sorted(set(layers) - rooms)}")


def _back_arrows(graph: dict[str, set[str]], layers: dict[str, int]) -> list[str]:
    """Imports of a room on the importer's own layer or above (its own room excepted)."""
    out = []
    for m, targets in sorted(graph.items()):
        for t in sorted(targets):
            a, b = _room(m), _room(t)
            if a != b and layers.get(b, 0) >= layers.get(a, 0):
                out.append(f"{m} -> {t} ({a} is on layer {layers.get(a)}, {b} on {layers.get(b)})")
    return out


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root), on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w), on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_runs_back_up_the_layers():
    arrows = _back_arrows(_import_graph(), _layers())
    assert not arrows, "imports back up the layers (docs/ARCHITECTURE.md, 'Layers'):\n" + "\n".join(arrows)


def test_no_import_circle_between_modules():
    circles = _circles(_import_graph())
    assert not circles, f"import circles: {circles}"


def test_the_checks_catch_a_back_arrow_and_a_circle():
    graph = {"urbannav_jax.data.store": {"urbannav_jax.training.loop"}, "urbannav_jax.training.loop": set(),
             "urbannav_jax.models.a": {"urbannav_jax.models.b"}, "urbannav_jax.models.b": {"urbannav_jax.models.a"}}
    assert _back_arrows(graph, {"data/": 3, "training/": 6, "models/": 4}) == [
        "urbannav_jax.data.store -> urbannav_jax.training.loop (data/ is on layer 3, training/ on 6)"]
    assert _circles(graph) == [["urbannav_jax.models.a", "urbannav_jax.models.b"]]


# ----------------------------------------------------------------------------- citations


def _repo_text_files() -> list[Path]:
    """Tracked and untracked-but-not-ignored text files (what the repository ships)."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True,
                             capture_output=True, text=True).stdout.split("\n")
        files = [REPO / f for f in out if f]
    except (OSError, subprocess.CalledProcessError):
        files = [p for p in REPO.rglob("*") if ".venv" not in p.parts and ".git" not in p.parts]
    suffixes = {".py", ".md", ".yaml", ".yml", ".toml", ".txt", ".cfg", ".sh"}
    return sorted(f for f in files if f.suffix in suffixes and f.is_file())


def test_reference_has_its_stable_sections():
    titles = re.findall(r"^## (.+?)\s*$", REFERENCE.read_text(encoding="utf-8"), re.M)
    missing = [t for t in REFERENCE_TITLES if t not in titles]
    assert not missing, f"docs/REFERENCE.md lost sections that code cites: {missing}"


def test_every_reference_citation_names_a_section():
    titles = set(re.findall(r"^## (.+?)\s*$", REFERENCE.read_text(encoding="utf-8"), re.M))
    cite = re.compile(r"REFERENCE\.md`?[,:]?\s*[\"']([^\"'\n<>]+)[\"']")  # "<Title>" is the placeholder
    bad = []
    for path in _repo_text_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            bad += [f"{path.relative_to(REPO)}:{lineno}: {t!r}" for t in cite.findall(line) if t not in titles]
    assert not bad, f"citations of docs/REFERENCE.md sections that do not exist (titles: {sorted(titles)}): {bad}"


def test_nothing_cites_a_document_the_repository_does_not_ship():
    # Built from pieces so that this file does not match itself.
    forbidden = re.compile(r"\b" + "SP" + r"EC\b|\.\./" + "shared|/work/" + "shared|[Ii]ssue" + r" [0-9]+|\(" + "issue")
    hits = []
    for path in _repo_text_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if forbidden.search(line):
                hits.append(f"{path.relative_to(REPO)}:{lineno}")
    assert not hits, f"cite docs/REFERENCE.md instead (COMMON text rule): {hits}"
