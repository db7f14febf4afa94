"""nuTruck control."""
