"""The layers of app/, held by reading the source (no import): the HTTP layer (app/api/) sits on
top and nothing below imports it; a route validates, calls the layer below and returns, so it
never ends a transaction and never borrows from another route file; and the packages split by
what they serve keep their files short."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
APP = ROOT / "app"
ROUTES = APP / "api" / "routes"
#: the packages whose files are held to MAX_LINES
SHORT = ("studies", "experiments", "replay", "api")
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


def test_the_packages_split_by_what_they_serve_keep_their_files_short():
    long = {}
    for package in SHORT:
        for p in (APP / package).rglob("*.py"):
            n = len(p.read_text().splitlines())
            if n > MAX_LINES:
                long[_rel(p)] = n
    assert long == {}, f"files over {MAX_LINES} lines: {long}"


def test_the_checks_see_the_files_they_hold():
    # an emptied glob would pass every test above: the layout they read is there
    assert {"replays.py", "sessions.py", "studies.py"} <= {p.name for p in ROUTES.glob("*.py")}
    for package in SHORT:
        assert len(list((APP / package).rglob("*.py"))) >= 2, package
