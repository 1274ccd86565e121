"""pointworld.model"""
