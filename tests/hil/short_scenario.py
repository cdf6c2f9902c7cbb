"""A 50 ms version of the paper's scenario, with criteria a 50 ms run meets (sweep and
plugin tests: short runs)."""

SHORT = """\
name = "short"
configuration = "single_support"
seed = 1
duration_s = 0.05
[model_errors]
mass = 0.05
inertia = 0.10
[plant]
valve_delay_ms = 1.0
[gait]
step_length_m = 0.15
step_height_m = 0.0
foot_lift_m = 0.02
speed_m_per_s = 0.2
pm_bar = "auto"  # the planner picks a pm each case holds (model errors move the need)
[[criteria]]
name = "zmp"
signal = "zmp_x_m"
min = -0.03
max = 0.03
[[criteria]]
name = "tracking"
signal = "joints.*.max_abs_tracking_error_deg"
max = 3.0
[[criteria]]
name = "no_safe_state"
signal = "safe_state_entries"
equals = 0
"""
