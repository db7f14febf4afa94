"""nuTruck vehicle."""
