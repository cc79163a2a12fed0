"""``--stages`` parsing for the commands, and the old home of the work behind them: replaying a
drive, the batch executor, cache keys, gates and JUnit now live in the library (evade.runner,
evade.gates) and are re-exported here for one release."""

from __future__ import annotations

from evade import stages as stage_table
from evade.gates import (METRIC_KEY, Gate, GateResult, GateSpec, evaluate_gates, flatten,  # noqa: F401
                         fmt_value, load_gates, metric_values, not_available)
from evade.runner import (Executor, cache_key, clear_run_dir, expand_inputs, junit_xml,  # noqa: F401
                          replay_drive, replay_task, run_names, warn_tuned_base)

STAGES = stage_table.names()  # the stages of evade.stages.TABLE when this module was imported


def parse_stages(text: str, option: str = "--stages") -> tuple[str, ...]:
    """``--stages nav,vse`` -> ("nav", "vse"); an unknown or empty list is a usage error (exit 2).
    The names are those of evade.stages.TABLE."""
    import difflib

    import click

    known = stage_table.names()
    items = [s.strip() for s in text.split(",")]
    names = [s for s in items if s]
    if not names:
        raise click.BadParameter(f"{text!r}: names no stage; expected a comma-separated list of "
                                 f"{', '.join(known)}, e.g. nav,vse", param_hint=option)
    for s in names:
        if s not in known:
            close = difflib.get_close_matches(s, known, n=1, cutoff=0.5)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise click.BadParameter(f"{text!r}: unknown stage '{s}'{hint}; expected some of {', '.join(known)}",
                                     param_hint=option)
    return tuple(dict.fromkeys(names))
