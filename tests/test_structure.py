"""The shape of the code: no import cycles, a simulator-free core, findable namespaces."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("torchrl_crit", "lerobot_ext")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _module_level_imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Modules of ours imported when ``name`` is imported (function-local imports excluded)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in tree.body:  # module level only: imports inside functions run later, not at import time
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def test_no_import_cycles_among_our_modules():
    files = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    known = set(files)
    graph = {name: _module_level_imports(path, name, known) for name, path in files.items()}
    for name in graph:  # importing a.b.c imports the packages a and a.b first: not a cycle of ours
        graph[name] = {t for t in graph[name] if not name.startswith(t + ".")}
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_every_core_module_imports_no_simulator_torchrl_env_or_lerobot():
    code = (
        "import importlib, pkgutil, sys, torchrl_crit.core as core\n"
        "for m in pkgutil.walk_packages(core.__path__, 'torchrl_crit.core.'): importlib.import_module(m.name)\n"
        "bad = [m for m in ('mujoco', 'lerobot', 'mani_skill', 'sapien', 'libero', 'gymnasium', 'torchrl.envs',\n"
        "                   'torchrl.collectors', 'lerobot_ext', 'torchrl_crit.envs', 'torchrl_crit.domains')\n"
        "       if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr[-2000:]


@pytest.mark.parametrize(("namespace", "names"), [
    ("torchrl_crit", ["CriticalPerturbation", "EpisodeWeightSampler", "AWRBCLoss", "RoutedPolicy", "ProposalConfig"]),
    ("torchrl_crit.envs", ["CriticalPerturbation", "ApplyPerturbation", "MujocoBodyForce", "TerrainBump"]),
    ("torchrl_crit.data", ["EpisodeWeightSampler", "collect_episodes", "EpisodeRecords"]),
    ("torchrl_crit.domains", ["PerturbationDomain", "Go2Domain", "PendulumDomain"]),
    ("torchrl_crit.evolve", ["Evolve", "register_domain", "evaluate_failure_rate", "finetune"]),
    ("lerobot_ext", ["CritRoutedPolicy", "WeightedEpisodeSampler", "select_demonstrations"]),
])
def test_namespaces_list_their_lazy_names_before_import_and_resolve_them(namespace, names):
    code = (
        f"import importlib, sys; ns = importlib.import_module({namespace!r}); listed = dir(ns)\n"
        f"missing = [n for n in {names!r} if n not in listed or n not in ns.__all__]\n"
        "resolved = [getattr(ns, n).__name__ for n in " + repr(names) + " if hasattr(getattr(ns, n), '__name__')]\n"
        "print(missing, resolved); sys.exit(1 if missing else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr[-2000:]


def test_the_api_page_lists_every_public_name():
    """docs/API.md names each public name of each namespace (one line each)."""
    import importlib

    page = (REPO / "docs" / "API.md").read_text()
    missing = []
    for namespace in ("torchrl_crit.core", "torchrl_crit.envs", "torchrl_crit.data", "torchrl_crit.domains",
                      "torchrl_crit.evolve", "torchrl_crit.objectives", "torchrl_crit.modules", "lerobot_ext"):
        module = importlib.import_module(namespace)
        missing += [f"{namespace}.{n}" for n in module.__all__ if f"`{n}`" not in page]
    assert not missing, f"docs/API.md does not list {missing}"
