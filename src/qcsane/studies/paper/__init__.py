"""The paper's studies of a model: the robustness grid (Fig. 5), sensitivity (Tables II, III), compare, shifts."""
