"""The layers of app/, held by reading the source (no import): the HTTP layer (app/api/) sits on
top and nothing below imports it; a route validates, calls the layer below and returns, so it
never ends a transaction and never borrows from another route file; no two modules import each
other, even through a chain or inside a function; and the packages split by what they serve
keep their files short."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
APP = ROOT / "app"
ROUTES = APP / "api" / "routes"
#: the packages split by what they serve (every file of app/ is held to MAX_LINES)
SHORT = ("sessions", "learner", "studies", "experiments", "replay", "api", "commands")
MAX_LINES = 400


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _module(path: Path) -> str:
    """``app/api/routes/x.py`` -> ``app.api.routes.x`` (a package's ``__init__`` its own name)."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(path: Path) -> set[str]:
    """Every module ``path`` imports, anywhere in it (a function's or ``TYPE_CHECKING``'s
    imports too), in full: ``from a.b import c`` counts ``a.b`` and ``a.b.c``, and a relative
    import is resolved against the module's package."""
    package = _module(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package[:len(package) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names.add(base)
            names |= {f"{base}.{a.name}" for a in node.names}
    return names


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def test_nothing_below_the_http_layer_imports_it():
    bad = {_rel(p): sorted(n for n in _imported(p) if _within(n, "app.api"))
           for p in APP.rglob("*.py")
           if not _within(_module(p), "app.api") and _module(p) != "app.main"}
    assert {k: v for k, v in bad.items() if v} == {}


def test_the_app_factory_is_the_one_module_outside_app_api_that_may_import_it():
    # app.main builds the FastAPI app from the routes: it is the top, not a layer below
    assert any(_within(n, "app.api") for n in _imported(APP / "main.py"))


def test_routes_never_end_a_transaction():
    bad = {}
    for p in ROUTES.rglob("*.py"):
        calls = [f"{n.func.attr}() at line {n.lineno}"
                 for n in ast.walk(ast.parse(p.read_text(), filename=str(p)))
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
                 and n.func.attr in ("commit", "rollback")]
        if calls:
            bad[_rel(p)] = calls
    assert bad == {}


def test_routes_import_nothing_from_another_route_file():
    routes = {_module(p) for p in ROUTES.glob("*.py") if p.name != "__init__.py"}
    bad = {}
    for p in ROUTES.glob("*.py"):
        me = _module(p)
        others = sorted(n for n in _imported(p)
                        if any(_within(n, r) for r in routes - {me}))
        if others:
            bad[_rel(p)] = others
    assert bad == {}


def test_every_file_of_app_is_short():
    long = {_rel(p): n for p in APP.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}, f"files over {MAX_LINES} lines: {long}"


def _runtime_imports(path: Path) -> set[str]:
    """The modules of app/ that ``path`` imports when it runs: everywhere, a function's imports
    included, but not those only for the type checker (``if TYPE_CHECKING:``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    hints = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
             and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
             for n in ast.walk(block)}
    modules = {_module(p) for p in APP.rglob("*.py")}
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in hints:
            continue
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return (names & modules) - {_module(path)}


def _import_time_modules(path: Path) -> set[str]:
    """Every module ``path`` imports when it is imported: its imports outside functions and
    outside ``if TYPE_CHECKING:`` (a class body runs at import too)."""
    names: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
            elif isinstance(node, ast.If) and not (isinstance(node.test, ast.Name)
                                                   and node.test.id == "TYPE_CHECKING"):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, (ast.ClassDef, ast.With, ast.Try)):
                visit(node.body)
                for extra in ("orelse", "finalbody"):
                    visit(getattr(node, extra, []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)

    visit(ast.parse(path.read_text(), filename=str(path)).body)
    return names


def test_viser_is_imported_by_the_first_recording_not_by_the_app():
    """viser (a third of a CPU-second to import) is imported where a recording is made: a
    server that records no replay never imports it."""
    eager = sorted(_rel(p) for p in APP.rglob("*.py") if "viser" in _import_time_modules(p))
    assert eager == []
    # the reader sees a module's imports (record.py imports numpy at once and viser later)
    record = APP / "replay" / "record.py"
    assert "numpy" in _import_time_modules(record) and "import viser" in record.read_text()


def test_no_import_circle_in_app_even_inside_functions():
    graph = {_module(p): _runtime_imports(p) for p in APP.rglob("*.py")}
    done: set[str] = set()

    def circle(start: str, path: list[str]) -> list[str] | None:
        for nxt in sorted(graph[path[-1]]):
            if nxt == start:
                return [*path, nxt]
            if nxt not in path and nxt not in done:
                found = circle(start, [*path, nxt])
                if found:
                    return found
        return None

    for module in sorted(graph):
        found = circle(module, [module])
        assert found is None, " -> ".join(found)
        done.add(module)
    assert sum(map(len, graph.values())) > 100  # the graph was read


def test_the_checks_see_the_files_they_hold():
    # an emptied glob would pass every test above: the layout they read is there
    assert {"replays.py", "sessions.py", "studies.py"} <= {p.name for p in ROUTES.glob("*.py")}
    for package in SHORT:
        assert len(list((APP / package).rglob("*.py"))) >= 2, package
