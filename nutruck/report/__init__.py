"""nuTruck report."""
