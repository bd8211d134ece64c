"""The MES gateway: an OPC UA server on the Machinery Job Management model."""
