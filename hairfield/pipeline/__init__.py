"""A run from a scene: the plan (`hairfield check`), the stages, the summary, and `run`.

`planning` says which stages a scene needs and what they cost; `layouts` builds the fibers
a scene asks for; `head_stage`, `coulomb_stage` and `fem_stage` are the stages; `runner`
runs them in order and writes the output folder.
"""

from hairfield.pipeline.planning import Plan, Stage, plan, resolve_scene
from hairfield.pipeline.runner import RunResult, run

__all__ = ["Plan", "RunResult", "Stage", "plan", "resolve_scene", "run"]
