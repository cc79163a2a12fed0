"""Presentation: metrics, tables, figures and the report (installed as evade.reports)."""

# the report's figure files, <key>.png: the keys of evade.reports.plots.FIGURES, here so that
# recognising a run directory's files (evade.runner.clear_run_dir) does not import matplotlib
FIGURE_KEYS = ("position_m_frame", "velocity_yaw_errors", "vse_states", "vse_adaptation", "control_inputs",
               "slip_angles", "top_view")
