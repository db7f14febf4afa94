"""nuTruck agents."""
