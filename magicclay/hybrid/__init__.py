"""magicclay.hybrid"""
