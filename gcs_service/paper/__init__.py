"""The paper's scenario offline (reproduce) and its figures (Fig. 2-5)."""
