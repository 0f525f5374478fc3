"""Ingest: recordings and pose tracks -> a synchronised ``episodes`` artifact (seed Sec. 4.1, App. A.1)."""
