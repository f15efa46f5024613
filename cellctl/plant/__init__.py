"""The cell in the plant (issue 17): what the daemon publishes for the plant's systems. MQTT
for historians and dashboards (mqtt.py); OPC UA and the fleet's PostgreSQL are to come."""
