"""nuTruck metrics."""
