"""memwing: membrane wing aeroelasticity after Smith & Shyy."""
