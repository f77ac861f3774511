"""Gain design: LMI synthesis (cvxpy + Clarabel), certification of every gain set,
and detector calibration from seeded fault-free simulations.

May import ftc_common.model, gcs_service.core and gcs_service.sim (calibration simulates); no
socket, asyncio, subprocess, zenoh or pymavlink."""
