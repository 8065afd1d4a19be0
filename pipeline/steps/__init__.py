"""The survey chain's steps, one module each, in the order they run (``STEPS``).

Each step module has ``run(ctx)`` (``ctx`` a :class:`StepContext`: the survey folder opened
once, the work folder and the :class:`ChainOptions`) returning its small summary, which it
also leaves in the work folder as ``<step>.json``. A step reads what earlier steps wrote in
the work folder (``pipeline.steps.workdir`` has the layout) and writes its own. The simulate
step also has ``prepare`` and ``run_batch`` (the flow runs the batches as tasks); the
diagnose step, run on demand (``trackstiff diagnose``), also ``evaluate``. Prefect tasks
(``flows/``) wrap one step each; ``pipeline.chain.SurveyChain`` runs them in-process.
"""

from pipeline.steps import (
    align,
    anomalies,
    compare,
    diagnose,
    ingest,
    invert,
    publish,
    simulate,
)
from pipeline.steps.context import StepContext
from pipeline.steps.options import ChainOptions, model_run_id, processing_key

# The order of a survey's run; simulate is optional (SurveyChain(simulate=False)) and
# diagnose is not part of it.
STEPS = (ingest, align, invert, simulate, compare, anomalies, publish)

__all__ = [
    "STEPS",
    "ChainOptions",
    "StepContext",
    "align",
    "anomalies",
    "compare",
    "diagnose",
    "ingest",
    "invert",
    "model_run_id",
    "processing_key",
    "publish",
    "simulate",
]
