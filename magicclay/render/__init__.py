"""magicclay.render"""
