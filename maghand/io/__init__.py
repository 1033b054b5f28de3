"""File and wire formats: the HDF5 recording, its streaming writer, the device's frame protocol and demodulation."""
