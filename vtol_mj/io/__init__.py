"""Run logs: the MCAP channels, the writer process, the reader, the Rerun recording."""
