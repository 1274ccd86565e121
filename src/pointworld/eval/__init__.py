"""pointworld.eval"""
