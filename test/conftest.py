import sys
from pathlib import Path

# the package imports from the repository root (the tests run from a checkout, built or not)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
