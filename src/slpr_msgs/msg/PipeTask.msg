# One routing task: connect start to target with a pipe of the given outer diameter.
string id
# Metres.
float64 diameter
Port start
Port target
