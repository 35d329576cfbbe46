"""magicclay.usd"""
