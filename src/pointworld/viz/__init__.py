"""pointworld.viz"""
