import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# launch.py and configs import from the repo root; tests import helper modules from here.
for p in (str(REPO), str(Path(__file__).parent)):
    if p not in sys.path:
        sys.path.insert(0, p)
os.environ.setdefault("MUJOCO_GL", "egl")
