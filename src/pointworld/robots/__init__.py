"""pointworld.robots"""
