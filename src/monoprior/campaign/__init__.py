"""The training campaign's library (``scripts/campaign.py`` and ``scripts/_tables.py`` are its entry
points): the cached evaluation of a weights file on the validation (and, for tables only, test) sets,
the score that ranks candidates, and a run folder's bookkeeping. Above ``training`` and ``pipeline``
(it runs both), below ``cli``."""

from .evaluation import EVAL_PROTOCOL, NAMES, PRIOR_NAME, SCORE_SETS, evaluate, run_summary, score

__all__ = ["EVAL_PROTOCOL", "NAMES", "PRIOR_NAME", "SCORE_SETS", "evaluate", "run_summary", "score"]
