"""lidarplace.localisation: from a query scan to its pose against a place database: `locate` (retrieval, then
registration of the top places and the map-free pose), verification and calibration, odometry, place scans."""
