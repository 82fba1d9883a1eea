"""Shared flax building blocks."""
