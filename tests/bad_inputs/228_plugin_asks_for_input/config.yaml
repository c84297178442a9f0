# acme_servo comes from plugin.py beside this file (loaded by the test)
devices:
  - {name: s1, type: acme_servo, node_id: 1, joint: j1}
