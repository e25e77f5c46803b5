"""oralscan.sim_twin.jaws — procedural labelled jaws and the Teeth3DS loader/exporter."""
