"""Synthetic scenes with known truth, for testing the mapping and registration stages against exact answers."""

from mapping.sim.parking_lot import ParkingLot, ParkingLotScan
from mapping.sim.site import Site, SiteScan, laser_scan, vision_cloud

__all__ = ["ParkingLot", "ParkingLotScan", "Site", "SiteScan", "laser_scan", "vision_cloud"]
