"""pointworld.data"""
