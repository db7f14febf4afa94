"""nuTruck sim."""
