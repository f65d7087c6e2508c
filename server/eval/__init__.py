"""The paper's evaluation (§5 and appendix) on this project's simulated scenes: `clasp eval`.

- `config`: the scene → network table, the compared variants, one run's settings (`EvalConfig`, `quick_config`);
- `networks`: which loaded network a variant gets (shipped weights, or the untrained stand-in);
- `recording`: stage one, the sim driver's robot records each (scene, trial) against the in-process service;
- `replay`: stage two, the same observations replayed into a fresh belief per variant, one CSV row per particle;
- `run`: the whole run (trial-major, optional worker processes, a progress bar), streaming CSVs;
- `results`, `plots`, `report`: statistics, the paper-style PNGs and RESULTS.md with the acceptance checks.
- `course`, `reach`, `ambiguity`, `contacts`: diagnostics run on recorded trials (`python -m server.eval.NAME
  RECORD…`): each method's course, how many vision-only draws explain each contact, which contacts more than one
  object explains, where the particles explain each contact and how large their shapes are.
"""

from server.eval.config import SCENE_MODELS, VARIANTS, EvalConfig, quick_config
from server.eval.run import evaluate

__all__ = ["SCENE_MODELS", "VARIANTS", "EvalConfig", "evaluate", "quick_config"]
