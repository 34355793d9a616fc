"""Pictures: matplotlib figures (plots) and the live Rerun viewer (live), each imported lazily."""
