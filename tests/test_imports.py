"""Package layout and import rules: folders map into dynamem.*, no bare modules, which package may import which.

The rules (checked on the source, function-level imports included, and on what an import really loads):

- ``protocol`` imports no other dynamem package; ``client`` and ``memory`` only ``protocol``;
- ``server`` imports ``protocol`` and ``memory``; of ``sim_eval`` only the scripted-expert backbone
  (server/adapters/scripted.py) imports anything: the privileged marker, and the tasks lazily;
- ``sim_eval`` is a consumer like the server: ``protocol``, ``client``, ``memory``; never ``server`` (it starts
  servers as processes);
- a server that hosts ``builtin`` loads no torch, robosuite, mujoco or sim_eval; the client no h5py either.
"""

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "client", "server", "memory", "sim_eval")
ALLOWED = {
    "protocol": {"protocol"},
    "client": {"protocol", "client"},
    "memory": {"protocol", "memory"},
    "server": {"protocol", "memory", "server"},
    "sim_eval": {"protocol", "client", "memory", "sim_eval"},
}
EXCEPTIONS = {("server/adapters/scripted.py", "sim_eval")}  # the experts' own backbone


def _imported_packages(path: Path) -> set[str]:
    """The dynamem packages a source file imports anywhere in it (absolute and relative imports)."""
    rel = path.relative_to(ROOT)
    here = list(rel.parts[:-1])  # the file's package as folders, e.g. ["server", "adapters"]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names = [node.module or ""]
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - (node.level - 1)] if node.level > 1 else here
            names = [".".join(["dynamem", *base, *(node.module.split(".") if node.module else [])])]
        else:
            continue
        for n in names:
            parts = n.split(".")
            if parts[0] == "dynamem" and len(parts) > 1 and parts[1] in PACKAGES:
                out.add(parts[1])
    return out


def test_packages_import_only_what_the_rules_allow():
    bad = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            for dep in _imported_packages(path) - ALLOWED[pkg]:
                if (rel, dep) not in EXCEPTIONS:
                    bad.append(f"{rel} imports dynamem.{dep}")
    assert not bad, bad


def test_the_rule_checker_sees_imports():
    """The static check reads function-level and relative imports (a checker that sees none passes anything)."""
    assert _imported_packages(ROOT / "server/adapters/scripted.py") >= {"protocol", "server", "sim_eval"}
    assert "memory" in _imported_packages(ROOT / "sim_eval/replay.py")
    assert "memory" in _imported_packages(ROOT / "server/cli.py")  # a lazy import inside a function
    assert _imported_packages(ROOT / "sim_eval/tasks/pick_place.py") == {"sim_eval"}  # from ..experts


def _loaded(code: str) -> list[str]:
    """Run ``code`` in a fresh interpreter; the heavy or foreign modules it loaded."""
    probe = ("; import sys; print([m for m in ('torch', 'robosuite', 'mujoco', 'h5py', 'dynamem.sim_eval', "
             "'dynamem.server') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code + probe], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    return ast.literal_eval(r.stdout.strip().splitlines()[-1])


def test_client_import_is_light():
    assert _loaded("import dynamem.client") == []


def test_a_server_hosting_builtin_loads_no_torch_robosuite_or_sim_eval():
    code = ("import dynamem.server.cli, dynamem.server.daemon; from dynamem.server.adapters import make_backbone; "
            "p = make_backbone('builtin'); assert p.spec.chunk_len >= 1")
    assert _loaded(code) == ["dynamem.server"]


def test_scripted_backbone_loads_robosuite_only_when_an_episode_begins():
    code = ("from dynamem.server.adapters import make_backbone; p = make_backbone('scripted'); "
            "assert type(p).__module__ == 'dynamem.server.adapters.scripted'")
    assert _loaded(code) == ["dynamem.sim_eval", "dynamem.server"]


def test_sim_eval_does_not_import_the_server():
    code = ("import dynamem.sim_eval.evaluate, dynamem.sim_eval.report, dynamem.sim_eval.replay, "
            "dynamem.sim_eval.eval_cli, dynamem.sim_eval.demos, dynamem.sim_eval.backbones, dynamem.sim_eval.cli")
    assert "dynamem.server" not in _loaded(code)


def test_no_bare_top_level_modules_installed():
    code = ("import importlib.util, sys, os; os.chdir('/'); sys.path = [p for p in sys.path if p not in ('', '.')];"
            "print([n for n in ('protocol', 'client', 'server', 'memory', 'sim_eval') "
            "if importlib.util.find_spec(n) is not None])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/", check=False)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr


def test_namespace_packages_resolve():
    for name in ("dynamem.protocol", "dynamem.client", "dynamem.server", "dynamem.memory", "dynamem.sim_eval"):
        assert importlib.util.find_spec(name) is not None, name
