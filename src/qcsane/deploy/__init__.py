"""Taking a trained spiking actor off the training machine: spike statistics and energy (more to come: export)."""
