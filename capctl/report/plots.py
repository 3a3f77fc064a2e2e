"""The paper's figures, as they were imported before their split (every name callers use kept here).

* :mod:`capctl.report.traces`: the trace loader (:func:`load_trace`) and one evaluation's alpha(t);
* :mod:`capctl.report.groups`: one panel per experiment of a group;
* :mod:`capctl.report.curves`: learning curves, learner vs expert and the ablations;
* :mod:`capctl.report.run_curves`: chosen runs' curves by trainer;
* :mod:`capctl.report.figbase`: what they share (:class:`Figure`, smoothing, the seed band).

The private helpers are reachable here as before too (``from m import _x as _x``: a re-export;
tests use ``plots._band``). capctl's own modules import from the new homes.
"""

from __future__ import annotations

from capctl.report.curves import CURVE_ABLATIONS, EXPERT_REWARD, LEARNER_REWARD, curves_figure
from capctl.report.curves import _buffer_roles as _buffer_roles
from capctl.report.curves import _grid as _grid
from capctl.report.curves import _label as _label
from capctl.report.curves import _series_names as _series_names
from capctl.report.figbase import Figure
from capctl.report.figbase import _band as _band
from capctl.report.figbase import _cat as _cat
from capctl.report.figbase import _save as _save
from capctl.report.figbase import _smooth as _smooth
from capctl.report.groups import GROUPS, ROLES, group_figure
from capctl.report.run_curves import RUN_METRICS, runs_figure
from capctl.report.run_curves import _trainer as _trainer
from capctl.report.traces import _horizon as _horizon
from capctl.report.traces import _trace_title as _trace_title
from capctl.report.traces import _what as _what
from capctl.report.traces import _who as _who
from capctl.report.traces import (
    evaluation_figure,
    load_trace,
    resolve_evaluation,
    trace_figure,
    trace_stem,
    write_evaluation_figure,
)

__all__ = ["GROUPS", "CURVE_ABLATIONS", "Figure", "load_trace", "trace_figure", "evaluation_figure",
           "write_evaluation_figure", "trace_stem", "group_figure", "curves_figure", "runs_figure",
           "ROLES", "RUN_METRICS", "EXPERT_REWARD", "LEARNER_REWARD", "resolve_evaluation"]
