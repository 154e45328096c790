"""memvla."""
