"""Offline simulation of the vehicle and the ground station together: the reference
engine, the fused-map batch engine and its worker processes.

May import ftc_common.model and gcs_service.core, and multiprocessing; no socket, asyncio,
zenoh or pymavlink."""
