"""The central PC's control stack (paper §3, Fig. 5).

Trajectory generator (§3.1, :mod:`host_pc.trajectory`), computed torque
(§3.2, eq. 3, :mod:`host_pc.computed_torque`), delta-p unit (§3.3, eqs. 4-7,
:mod:`host_pc.delta_p`), the 2 kHz host cycle (:mod:`host_pc.cycle`, wired to a
``bus`` link by :mod:`host_pc.link_io`) and its wall-clock real-time loop
(:mod:`host_pc.realtime`). The host's model of the robot is
:mod:`plant.mechanics` and :mod:`plant.joints` built with *estimated*
parameters; it talks to the robot only through a ``bus`` link. docs/control.md
describes the design.
"""
