"""The live ground-station service: the MAVLink adapter and the asyncio process that
drives the core per vehicle and publishes on the bus.

May import gcs_service.core, gcs_service.bus, ftc_common; not gcs_service.sim or
gcs_service.design."""
