"""Reference engines that hydrojax is checked against (imported lazily; not used by the simulator)."""
