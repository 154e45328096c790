"""Package layout: folders map into dynamem.*, no bare modules, light client import."""

import importlib.util
import subprocess
import sys


def test_client_import_is_light():
    code = ("import sys, dynamem.client; heavy = [m for m in ('torch', 'robosuite', 'mujoco', 'h5py') "
            "if m in sys.modules]; print(heavy); sys.exit(1 if heavy else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_no_bare_top_level_modules_installed():
    code = ("import importlib.util, sys, os; os.chdir('/'); sys.path = [p for p in sys.path if p not in ('', '.')];"
            "print([n for n in ('protocol', 'client', 'server', 'memory', 'sim_eval') "
            "if importlib.util.find_spec(n) is not None])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert r.stdout.strip() == "[]", r.stdout + r.stderr


def test_namespace_packages_resolve():
    for name in ("dynamem.protocol", "dynamem.client", "dynamem.server", "dynamem.memory", "dynamem.sim_eval"):
        assert importlib.util.find_spec(name) is not None, name
