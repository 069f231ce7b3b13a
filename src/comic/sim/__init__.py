"""Batched MuJoCo physics: many environments stepped together."""
