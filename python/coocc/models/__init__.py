"""The Co-Occ model: camera and LiDAR branches, fusion, occupancy decoder, rendering."""
