"""The central PC's control stack (paper §3, Fig. 5).

Will hold: the trajectory generator (§3.1), the computed-torque controller
(§3.2, eq. 3), the delta-p unit (§3.3, eqs. 4-7), the 2 kHz host cycle and its
wall-clock real-time loop. It talks to the robot only through a ``bus`` link.
"""
