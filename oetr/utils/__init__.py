"""Leaf helpers: the torch device, weights inside wheels, drawing."""
