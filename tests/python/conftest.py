import sys
from pathlib import Path

# The package under test lives at the repository root (endfuser_torch/).
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
