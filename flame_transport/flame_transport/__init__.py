"""Flower Messages over ROS 2: conversion to and from flame_msgs, checksums, validation, QoS."""
