"""magicclay.guidance"""
