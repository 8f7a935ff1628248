"""The science core: world, SLAM, virtual map, frontiers, planner, policies, the episode loop."""

#: The science core's version: raise it with any change that alters a trial's numbers (a world, a
#: noise draw, SLAM, a metric, a policy's choice). Run folders record it (with a fingerprint of
#: these sources) and reference results made under another version are refused (docs/reference.md).
CORE_VERSION = 1
