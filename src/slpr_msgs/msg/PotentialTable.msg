# The potential-energy table (Eq. 11) for one pipe diameter, latched on /slpr/potential_table.
std_msgs/Header header
uint64 version
# Metres: the pipe diameter the table was built for.
float64 diameter
# Grid geometry, metres: cell (i_z, i_rho, i_theta) spans z_min + i_z*cell_size,
# rho_min + i_rho*cell_size and theta = i_theta*cell_size/rho_min (radians).
float64 z_min
float64 rho_min
float64 cell_size
# [n_z, n_rho, n_theta]
uint32[3] shape
# Row-major (z, rho, theta) potentials, dimensionless.
float32[] data
# SHA-256 (hex) of the repulsive grid: one byte per cell in the order of `data`, 1 where the cell
# centre lies in a repulsive zone or outside the layout space. With `data` it lets a planner prove
# that the table it plans on is this one.
string repulsive_sha256
