"""The vehicle without I/O (sans-I/O): its state machine, parameters and message
intervals. Frames in, frames out, time passed in.

May import ftc_common.config, ftc_common.errors, ftc_common.model and ftc_common.mavlink's
codec types; no socket, asyncio or subprocess."""
