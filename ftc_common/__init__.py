"""Pieces shared by the vehicle and the ground station: configuration, the plant model,
fault profiles, errors, and the MAVLink contract (hardened codec, signing, transport)."""
