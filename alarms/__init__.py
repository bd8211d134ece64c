"""The alarms service: ISA-18.2 alarm engine, journal and KPIs."""
