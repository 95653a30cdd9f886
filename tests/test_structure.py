"""The shape of the code: no import cycles, a simulator-free core, findable namespaces."""

import ast
import re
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


def _imports(path: Path, name: str, known: set[str], *, module_level: bool = True) -> set[str]:
    """Modules of ours that ``name`` imports: at module level (what importing it runs), or anywhere in its body."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in (tree.body if module_level else ast.walk(tree)):  # imports inside functions run later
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
    graph = {name: _imports(path, name, known) for name, path in files.items()}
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
    ("torchrl_crit.config", ["register_domain", "make_domain", "validate_recipe_config", "recipe_path"]),
    ("torchrl_crit.evaluate", ["evaluate_failure_rate", "fit_value_criticality", "ValueFitConfig", "load_reference"]),
    ("torchrl_crit.evolve", ["Evolve", "finetune", "make_loss", "RunDir"]),
    ("torchrl_crit.objectives", ["AWRBCLoss", "OfflinePPOLoss", "FailureCriticBCLoss", "monte_carlo_return"]),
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
                      "torchrl_crit.config", "torchrl_crit.evaluate", "torchrl_crit.evolve",
                      "torchrl_crit.objectives", "torchrl_crit.modules", "lerobot_ext"):
        module = importlib.import_module(namespace)
        missing += [f"{namespace}.{n}" for n in module.__all__ if f"`{n}`" not in page]
    assert not missing, f"docs/API.md does not list {missing}"


@pytest.mark.parametrize(("layer", "never"), [
    ("torchrl_crit.evaluate", ("torchrl_crit.evolve",)),  # the evaluator is a product of its own
    ("torchrl_crit.config", ("torchrl_crit.evaluate", "torchrl_crit.evolve")),  # below both
    ("torchrl_crit.objectives", ("torchrl_crit.evaluate", "torchrl_crit.evolve", "torchrl_crit.config")),
])
def test_layers_import_nothing_above_them_even_inside_functions(layer, never):
    files = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    known = set(files) | {"torchrl_crit.recipes"}
    bad = {name: sorted(t for t in _imports(path, name, known, module_level=False) if t.startswith(never))
           for name, path in files.items() if name == layer or name.startswith(layer + ".")}
    bad = {name: targets for name, targets in bad.items() if targets}
    assert not bad, f"{layer} must not import {never}: {bad}"


def test_one_objective_per_module():
    """``torchrl_crit/objectives/``: each module defines at most one loss class (TorchRL's layout)."""
    import importlib

    from torchrl.objectives import LossModule

    for path in sorted((REPO / "torchrl_crit" / "objectives").glob("*.py")):
        if path.name == "__init__.py":
            continue
        module = importlib.import_module(_module_name(path))
        losses = [n for n, obj in vars(module).items() if isinstance(obj, type) and issubclass(obj, LossModule)
                  and obj.__module__ == module.__name__]
        assert len(losses) <= 1, f"{path.name} defines {losses}: one objective per module"


#: Modules allowed over :data:`MAX_MODULE_LINES`, and why (each is one concept whose parts would scatter).
LONG_MODULES = {
    "torchrl_crit/domains/go2/terrain.py": "one gymnasium env class: MuJoCo model, gait, failure checks",
    "torchrl_crit/toy/information_density.py": "the self-contained information-density experiment",
    "lerobot_ext/selection.py": "demonstration selection: LIBERO's eps-mixture and RoboTwin's recipe share its helpers",
}
MAX_MODULE_LINES = 450


def test_no_module_over_450_lines_but_the_stated_exceptions():
    long = {str(p.relative_to(REPO)): len(p.read_text().splitlines()) for pkg in PACKAGES
            for p in (REPO / pkg).rglob("*.py")}
    over = {path: n for path, n in long.items() if n > MAX_MODULE_LINES and path not in LONG_MODULES}
    assert not over, f"modules over {MAX_MODULE_LINES} lines (split them by concept, or state why in LONG_MODULES): {over}"
    assert len((REPO / "torchrl_crit" / "evolve" / "loop.py").read_text().splitlines()) <= 250, \
        "evolve/loop.py keeps the orchestration only (<= 250 lines): stages go in their own modules"


_CONFIG_GET = re.compile(r"\b(cfg|loop|eval|ev|collector|optim|loss|evaluation|logger|env|perturbation|criticality)"
                         r"(\.[a-z_]+)*\.get\(\s*[\"'][a-z_]+[\"']\s*,")


def test_evolve_reads_no_config_key_with_a_default_of_its_own():
    """``evolve/`` reads typed groups (:func:`torchrl_crit.config.schema.group_config`): defaults live in the schema."""
    found = [f"{p.name}:{i}: {line.strip()}" for p in sorted((REPO / "torchrl_crit" / "evolve").glob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1) if _CONFIG_GET.search(line)]
    assert not found, "config .get(key, default) in evolve/ (give the key its default in the schema): " + "; ".join(found)


def test_the_config_get_pattern_finds_what_it_is_for():
    assert _CONFIG_GET.search('x = int(ctx.cfg.eval.get("exact_episodes", 0))')
    assert _CONFIG_GET.search("w = float(loss.get('clip_epsilon', 0.2))")
    assert not _CONFIG_GET.search('heads = state.get("config", {})')  # a checkpoint's dict, not a config group


# -- results out of the diary: benchmarks are timings, studies are folders, every cited results file exists ------
STUDY_SECTIONS = ("## Command", "## Table", "## Conclusion", "## What did not work")


def test_benchmarks_hold_performance_scripts_only_and_one_screen_each():
    scripts = sorted(p.stem for p in (REPO / "benchmarks").glob("*.py"))
    readme = (REPO / "benchmarks" / "README.md").read_text()
    assert len(readme.splitlines()) <= 300, "benchmarks/README.md: one screen per benchmark (<= 300 lines in all)"
    makefile = (REPO / "Makefile").read_text()
    for name in scripts:
        assert f"`benchmarks/{name}.py`" in readme, f"benchmarks/README.md has no section for {name}.py"
        assert re.search(rf"^BENCHMARKS :=.*\b{name}\b", makefile, flags=re.M), f"make bench does not run {name}.py"


def test_every_study_is_a_folder_with_its_readme_sections():
    studies = sorted(p for p in (REPO / "studies").iterdir() if p.is_dir())
    assert studies
    for study in studies:
        readme = (study / "README.md").read_text()
        missing = [s for s in STUDY_SECTIONS if s not in readme]
        assert not missing, f"{study.name}/README.md lacks {missing}"
        assert (study / "results").is_dir(), f"{study.name} keeps no results"


def _expand(pattern: str) -> list[str]:
    """``a_{x,y}_seed{0..2}.json`` -> the named files (shell-style brace expansion)."""
    match = re.search(r"\{([^{}]*)\}", pattern)
    if not match:
        return [pattern]
    body = match.group(1)
    if ".." in body:
        low, high = body.split("..")
        options = [str(i) for i in range(int(low), int(high) + 1)]
    else:
        options = body.split(",")
    return [p for o in options for p in _expand(pattern[:match.start()] + o + pattern[match.end():])]


def test_every_results_file_a_readme_cites_is_committed():
    """Each ``results/...`` path named in a study README or docs/RESULTS.md exists (braces expanded, globs match)."""
    pages = [*(REPO / "studies").glob("*/README.md"), REPO / "docs" / "RESULTS.md"]
    missing, cited = [], 0
    for page in pages:
        for path in re.findall(r"`((?:studies/[a-z0-9_]+/)?results/[^`\s]+)`", page.read_text()):
            for one in _expand(path):
                cited += 1
                where = REPO / one if one.startswith("studies/") else page.parent / one
                if not (any(where.parent.glob(where.name)) if "*" in one else where.exists()):
                    missing.append(f"{page.relative_to(REPO)}: {one}")
    assert cited > 20 and not missing, missing


def test_brace_expansion_of_cited_paths():
    assert _expand("r/a_{x,y}_s{0..1}.json") == ["r/a_x_s0.json", "r/a_x_s1.json", "r/a_y_s0.json", "r/a_y_s1.json"]
    assert _expand("r/a{,_b}.md") == ["r/a.md", "r/a_b.md"]
