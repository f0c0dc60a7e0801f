"""world: the field as the user gives it, in the local frame the rest of the code works in.

Owns the occupancy grid and its inflation (`grid`), ROS map_server maps (`rosmap`), the
ground's elevation model (`dem`), fields drawn as vector data (`vector_field`), where the map
frame is on the Earth (`georef`), the field assembled for a mission (`field`) and the
unmapped obstacles' geometry (`obstacles`).

May import: `errors`, `signals`, `math`; rasterio, pyproj, shapely, Pillow, scipy.
"""
