"""Transport: UDP links with a peer policy, and the seeded link emulator (netem).

May import asyncio and socket, ftc_common.errors; nothing of MAVLink beyond bytes."""
