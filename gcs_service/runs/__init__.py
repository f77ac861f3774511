"""Running the vehicle and the service as processes: the live runner (placement,
start-up, tlog decoding), the scripted MAVLink client and fault injection, the demo."""
