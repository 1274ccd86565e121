"""pointworld.annotate"""
