"""Every figure VorSLAM draws (the only package that imports matplotlib)."""
