"""nuTruck learning."""
