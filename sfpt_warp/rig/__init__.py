"""Rigs: skinned glTF characters, BVH motion capture, retargeting onto anny."""
