"""pointworld.plan"""
