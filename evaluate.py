"""PREFAIL-JAX evaluation (causal metrics, plots, ablations).

Not built yet: it arrives with the predictor issue (issue 6). Running it says so and exits with 2,
so no script mistakes it for a finished evaluation.
"""

import sys

if __name__ == "__main__":
    print("evaluate.py: evaluation is not implemented yet (see issue 6); nothing was evaluated.",
          file=sys.stderr)
    sys.exit(2)
