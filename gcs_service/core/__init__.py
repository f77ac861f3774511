"""The numerical core of the ground station: the FTC law (observer (7), Delta-e filter,
u_add (39)), the residual detector, the per-vehicle channel. Arrays and times in, arrays
and typed events out.

May import numpy, ftc_common.config, ftc_common.errors and ftc_common.model; no socket,
asyncio, subprocess, multiprocessing, zenoh or pymavlink."""
