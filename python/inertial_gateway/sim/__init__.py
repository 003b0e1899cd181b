"""The simulated car: `model` (a drive with every sensor error, as numpy arrays or written in the interchange layout)
and `player` (a drive played in real time into pseudo-terminals, as the wheel receiver and the GPS would)."""

from .model import SCENARIOS, SimulatedDrive, simulate, write_drive

__all__ = ["SCENARIOS", "SimulatedDrive", "simulate", "write_drive"]
