"""Ground-station service: observer residual monitor, FTC corrections, Zenoh alarms."""
