"""`pds viz`: the meshcat view of the robots on the network."""
