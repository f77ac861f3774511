"""The plant model and what is computed from it, without I/O: exact discretization,
fault profiles, gain sets, the plant under its autopilot, the correction guard.

May import numpy, scipy, tomllib and ftc_common.config / ftc_common.errors only: no socket,
asyncio, subprocess, zenoh or pymavlink (import-linter holds it to that)."""
