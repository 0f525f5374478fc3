"""Small single-purpose torch modules of ProxiDex (seed App. B)."""
