"""The paper's studies: robustness (Fig. 5), sensitivity (Tables II, III), comparison; their tables and figures."""
