"""Generators of test and sample data: shapes, RGB-D views, demonstrations, MCAP recordings, a hand model."""
