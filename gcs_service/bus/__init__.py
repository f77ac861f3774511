"""Eclipse Zenoh: session configuration, the publishers and queryables, the durable
alarm log, and the monitor that reads them back."""
