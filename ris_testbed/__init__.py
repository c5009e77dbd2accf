"""ris_testbed"""
