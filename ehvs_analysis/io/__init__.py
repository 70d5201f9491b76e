"""Files the package writes and reads: atomic output, protobuf MCAP, run files, provenance."""
