"""ue_agent"""
