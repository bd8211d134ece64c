"""The CANopen gateway: the only holder of the CAN bus, supervisor of the CiA 402 drives.

The process and capability wiring (`_service`, `__main__`) adapts the bus to Cap'n Proto.
"""
