"""Overhead measurements (Table 10): parameters, FLOPs and operators, latency.

Every policy is reached through its package's ``benchmark`` module (:mod:`.policies`).
"""
