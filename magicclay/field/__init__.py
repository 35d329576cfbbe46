"""magicclay.field"""
