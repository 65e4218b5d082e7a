"""Drive links: one module per drive profile, each behind the interface in ``base``."""
