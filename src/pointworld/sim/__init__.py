"""pointworld.sim"""
