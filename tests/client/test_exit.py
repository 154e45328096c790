import subprocess
import sys
import textwrap


def test_process_exits_without_close(builtin_server):
    """A script that never calls close() must still exit (a callback subscriber would keep it alive)."""
    code = textwrap.dedent(f"""
        import numpy as np
        from dynamem.client import PolicyClient
        from dynamem.protocol.transport import ZenohOptions
        c = PolicyClient({builtin_server.name!r}, namespace={builtin_server.namespace!r},
                         zenoh=ZenohOptions(mode="client", connect=({builtin_server.endpoint!r},)))
        c.act({{"observation/state": np.zeros(8, np.float32)}})
        print("done")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=30)
    assert r.returncode == 0 and "done" in r.stdout, r.stderr
