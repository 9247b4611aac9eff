import sys
from pathlib import Path

# test helpers (scenes.py) import as plain modules; the package imports from the repository root
HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]
