"""The jobs service: ISA-95 job orders, their store and the sequencer."""
