"""The MAVLink 2 contract both sides share: the hardened codec and its fast framing,
signing and key files, tlog recording, telemetry in both directions.

May import pymavlink, ftc_common.config, ftc_common.errors and ftc_common.model; no sockets
(transport is ftc_common.io)."""
