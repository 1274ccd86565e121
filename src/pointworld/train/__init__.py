"""pointworld.train"""
