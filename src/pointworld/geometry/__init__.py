"""pointworld.geometry"""
