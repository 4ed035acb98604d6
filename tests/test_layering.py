import subprocess
import sys


def test_radp_guide_imports_neither_core_nor_bench():
    code = ("import sys, radp_guide, radp_guide.kinematics, radp_guide.collision; "
            "bad = [m for m in sys.modules if m.startswith(('radp_core', 'radp_bench'))]; "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
