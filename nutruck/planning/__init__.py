"""nuTruck planning."""
